"""What is done and what is left of a suite, from its files alone (no Ray, no simulator)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from msgbench.run.results import DONE, FAILED, MISSING, cell_status
from msgbench.suite.plan import Plan, StreamJob, make_plan
from msgbench.suite.schema import Suite


def stream_cached(job: StreamJob, cache: Path | None = None) -> bool:
    """Whether the stream's checkpoint is in the cache (an epoch budget needs the demos
    to resolve its step count: without them it counts as not cached)."""
    if job.epochs is None:
        return job.path(None, cache).is_file()
    demo_path = job.demos.path(cache)
    if not (demo_path / "manifest.json").is_file():
        return False
    from msgbench.data.demos import load_demo_set
    from msgbench.run.stages import n_samples

    return job.path(n_samples(job, load_demo_set(demo_path)), cache).is_file()


def work_left(suite: Suite, suite_dir: Path, cache: Path | None = None, workers: int | None = None) -> dict[str, Any]:
    """Counts of the work left, and its estimated wall time from the measured rates
    (``run.rates``) on ``workers`` workers (default: one per core)."""
    import os

    from msgbench.run import rates

    plan = make_plan(suite)
    todo = [c for c in plan.cells if cell_status(suite_dir, c.key) != DONE]
    streams = {j.id: j for c in todo for s in c.streams for j in s}
    to_train = [j for j in streams.values() if not stream_cached(j, cache)]
    demos = {j.demos.key: j.demos for j in to_train}
    to_record = [j for j in demos.values() if not (j.path(cache) / "manifest.json").is_file()]
    est = rates.estimate(plan, todo, to_record, to_train, rates.load_rates(cache), workers=workers or os.cpu_count() or 1)
    return dict(cells=len(plan.cells), cells_done=len(plan.cells) - len(todo),
                streams=len(plan.stream_jobs), streams_to_train=len(to_train),
                episodes=sum(len(c.eval_seeds) for c in todo), estimate=est)


def print_status(plan: Plan, suite_dir: Path, console) -> dict[str, int]:
    """A table of methods x tasks: success where done, 'failed' / '-' otherwise."""
    import json

    from rich.table import Table

    from msgbench.run.results import cell_dir

    counts = {DONE: 0, FAILED: 0, MISSING: 0}
    tasks = list(dict.fromkeys(c.task.name for c in plan.cells))
    cells: dict[tuple[str, str], list[str]] = {}
    for c in plan.cells:
        st = cell_status(suite_dir, c.key)
        counts[st] += 1
        text = {"failed": "[red]failed[/red]", "missing": "-"}.get(st)
        if st == DONE:
            m = json.loads((cell_dir(suite_dir, c.key) / "metrics.json").read_text())
            text = f"{m['successes']}/{m['episodes']}"
        cells.setdefault((c.method.label(), c.task.name), []).append(text)
    table = Table(title=f"{plan.suite.name}: {counts[DONE]} done, {counts[FAILED]} failed, "
                        f"{counts[MISSING]} to run (of {len(plan.cells)} cells)")
    table.add_column("method")
    for t in tasks:
        table.add_column(t, overflow="fold")
    for label in dict.fromkeys(c.method.label() for c in plan.cells):
        table.add_row(label, *[" ".join(cells.get((label, t), [])) for t in tasks])
    console.print(table)
    return counts

