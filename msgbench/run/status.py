"""What is done and what is left of a suite, from its files alone (no Ray, no simulator)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from msgbench.checksum import ChecksumError, verify_folder
from msgbench.data.demos import load_demo_set
from msgbench.policy.checkpoint_header import CheckpointError, verify_checkpoint
from msgbench.results import CORRUPT, DONE, FAILED, MISSING, cell_dir, cell_status, retry_counts
from msgbench.run import rates
from msgbench.run.stages import n_samples
from msgbench.suite.plan import DemoJob, Plan, StreamJob, make_plan
from msgbench.suite.schema import Suite


def demos_cached(job: DemoJob, cache: Path | None = None) -> bool:
    """Whether the demo set is in the cache, whole and matching its SHA256SUMS."""
    path = job.path(cache)
    if not (path / "manifest.json").is_file():
        return False
    try:
        verify_folder(path, "")
    except (ChecksumError, OSError):
        return False
    return True


def _checkpoint_sound(path: Path) -> bool:
    try:
        verify_checkpoint(path.read_bytes(), path)
    except (CheckpointError, OSError):
        return False
    return True


def stream_cached(job: StreamJob, cache: Path | None = None) -> bool:
    """Whether the stream's checkpoint is in the cache and matches its SHA-256 (an epoch
    budget needs the demos to resolve its step count: without them it counts as not cached)."""
    if job.epochs is None:
        return _checkpoint_sound(job.path(None, cache))
    if not demos_cached(job.demos, cache):
        return False
    return _checkpoint_sound(job.path(n_samples(job, load_demo_set(job.demos.path(cache))), cache))


def work_todo(suite: Suite, suite_dir: Path, cache: Path | None = None):
    """What a run would do now: (plan, the cells not done (missing, failed or corrupt), the
    demo sets not in the cache (or damaged there), the streams not in the cache)."""
    plan = make_plan(suite)
    todo = [c for c in plan.cells if cell_status(suite_dir, c.key) != DONE]
    streams = {j.id: j for c in todo for s in c.streams for j in s}
    demos = {c.demos.key: c.demos for c in todo}
    to_train = [j for j in streams.values() if not stream_cached(j, cache)]
    to_record = [j for j in demos.values() if not demos_cached(j, cache)]
    return plan, todo, to_record, to_train


def epoch_budget_steps(stream_jobs, cache: Path | None = None) -> dict[str, int]:
    """Stream job id -> step count, for the epoch budgets whose demos are in the cache."""
    out: dict[str, int] = {}
    loaded: dict[str, Any] = {}
    for job in stream_jobs:
        if job.epochs is None or not demos_cached(job.demos, cache):
            continue
        if job.demos.key not in loaded:
            loaded[job.demos.key] = load_demo_set(job.demos.path(cache))
        out[job.id] = job.train_config(n_samples(job, loaded[job.demos.key])).steps
    return out


def work_left(suite: Suite, suite_dir: Path, cache: Path | None = None, workers: int | None = None) -> dict[str, Any]:
    """What a run would do now (:func:`work_todo`): cells not done, the demo sets and
    streams to make, their episodes, and the estimated wall time of it all from the
    measured rates (``run.rates``) on ``workers`` workers (default: one per core), with
    each stage's floor."""
    plan, todo, to_record, to_train = work_todo(suite, suite_dir, cache)
    est = rates.estimate(plan, todo, to_record, to_train, rates.load_rates(cache),
                         workers=workers or os.cpu_count() or 1, steps=epoch_budget_steps(to_train, cache))
    return dict(cells=len(plan.cells), cells_done=len(plan.cells) - len(todo),
                streams=len(plan.stream_jobs), streams_to_train=len(to_train), demos_to_record=len(to_record),
                episodes=sum(len(c.eval_seeds) for c in todo), estimate=est)


def print_status(plan: Plan, suite_dir: Path, console) -> dict[str, int]:
    """A table of methods x tasks: success where done, 'failed' / '-' otherwise."""
    from rich.table import Table

    counts = {DONE: 0, FAILED: 0, MISSING: 0, CORRUPT: 0}
    tasks = list(dict.fromkeys(c.task.label for c in plan.cells))
    cells: dict[tuple[str, str], list[str]] = {}
    for c in plan.cells:
        st = cell_status(suite_dir, c.key)
        counts[st] += 1
        text = {FAILED: "[red]failed[/red]", MISSING: "-", CORRUPT: "[red]corrupt[/red]"}.get(st)
        if st == DONE:
            m = json.loads((cell_dir(suite_dir, c.key) / "metrics.json").read_text())
            text = f"{m['successes']}/{m['episodes']}"
        cells.setdefault((c.method.label(), c.task.label), []).append(text)
    corrupt = f", {counts[CORRUPT]} corrupt (run redoes them)" if counts[CORRUPT] else ""
    table = Table(title=f"{plan.suite.name}: {counts[DONE]} done, {counts[FAILED]} failed, "
                        f"{counts[MISSING]} to run{corrupt} (of {len(plan.cells)} cells)")
    table.add_column("method")
    for t in tasks:
        table.add_column(t, overflow="fold")
    for label in dict.fromkeys(c.method.label() for c in plan.cells):
        table.add_row(label, *[" ".join(cells.get((label, t), [])) for t in tasks])
    console.print(table)
    retries = retry_counts(suite_dir)
    if retries:
        kinds = ", ".join(f"{n} {kind}" for kind, n in sorted(retries.items()))
        console.print(f"retries: {sum(retries.values())} ({kinds}); each with its error in {suite_dir}/events.jsonl")
    return counts

