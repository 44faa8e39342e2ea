"""Run a suite's plan on Ray: demos -> streams -> cells, each artefact once, resumable.

The driver owns every file. Workers get their inputs as bytes through Ray's object
store and return their artefacts as bytes, so no shared filesystem is assumed; the
driver writes each one atomically (a temporary name, then a rename). A rerun skips
whatever is already written, so ``kill -9`` loses only the work in flight.

Every artefact is verified against its SHA-256 when the driver reads it from its cache or
receives it from a worker; a damaged cache entry or cell is logged (``*_corrupt``),
removed and made again, never reused. Failed tasks are retried by the driver, not by Ray,
so that each retry is logged (``retry``, with the error that caused it).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

from msgbench.atomic import write_file
from msgbench.checksum import ChecksumError, read_folder, spent, verify_files
from msgbench.data.demos import load_demo_set
from msgbench.policy.checkpoint_header import CheckpointError, verify_checkpoint
from msgbench.provenance import git_state, machine, packages, provenance
from msgbench.results import CORRUPT, DONE, RETRY_EVENT, cell_dir, cell_status, collect_table, verify_cell
from msgbench.run import rates, stages
from msgbench.run.artefacts import write_folder
from msgbench.run.eta import Eta
from msgbench.run.progress import PlainProgress, format_clock
from msgbench.run.results import EventLog, write_cell, write_failure
from msgbench.run.stages import n_samples, run_cell_job
from msgbench.suite.plan import Cell, Plan, StreamJob


@dataclasses.dataclass
class RunSummary:
    cells: int
    done: int
    failed: int
    skipped: int
    seconds: float
    workers: int
    threads: int


def _init_ray(workers: int, address: str | None) -> None:
    import ray

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if address:
        ray.init(address=address, log_to_driver=False)
    else:  # "local": never join a cluster that happens to run on this machine
        ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False)


def _error_text(e: BaseException) -> str:
    """The remote traceback as plain text (Ray colours it for terminals)."""
    return re.sub(r"\x1b\[[0-9;]*m", "", str(e)).strip() or repr(e)


def _remove(path: Path) -> None:
    """Remove a damaged cache entry (a folder or a file), so that nothing reuses it."""
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists():
        path.unlink()


class _Driver:
    def __init__(self, plan: Plan, suite_dir: Path, cache: Path | None, threads: int, retries: int,
                 log: EventLog, progress, streams: list[StreamJob], provenance: dict[str, Any] | None = None):
        import ray

        self.ray, self.plan, self.suite_dir, self.cache = ray, plan, suite_dir, cache
        self.threads, self.log, self.progress = threads, log, progress
        self.retries, self.provenance = retries, provenance
        # Ray retries nothing itself: the driver does (``submit``), and logs each retry
        opts = dict(num_cpus=1, max_retries=0, retry_exceptions=False)
        # simulator stages get a fresh worker process each, so no simulator state leaks
        self.record = ray.remote(max_calls=1, **opts)(_measured(stages.run_demo_job))
        self.train = ray.remote(**opts)(_measured(stages.run_stream_job))
        self.evaluate = ray.remote(max_calls=1, **opts)(_measured(_evaluate_flat))
        self.checksum_seconds = 0.0  # the workers' time in msgbench.checksum, summed
        self.demo_ref: dict[str, Any] = {}
        self.stream_ref: dict[str, Any] = {}
        self.failed: dict[str, str] = {}  # demo key or stream id -> error
        self.pending: dict[Any, tuple[str, Any, float, int, Any]] = {}  # ref -> kind, ident, t0, attempt, call
        self.local_demos: dict[str, Any] = {}
        self.streams_of: dict[str, list[StreamJob]] = {}  # demo key -> the streams trained on it
        for job in streams:
            self.streams_of.setdefault(job.demos.key, []).append(job)

    def submit(self, kind: str, ident: Any, call, attempt: int = 0) -> None:
        """Start ``call()`` (a Ray ``.remote`` call) as attempt ``attempt`` of a task."""
        self.pending[call()] = (kind, ident, time.time(), attempt, call)
        self.progress.start(kind, ident)

    def corrupt(self, kind: str, ident: str, path: Path, error: str) -> None:
        """A damaged cache entry: logged with the file it names, removed, made again."""
        self.log(f"{kind}_corrupt", ident, path=str(path), error=error)
        _remove(path)

    # demos -------------------------------------------------------------------------
    def start_demos(self, keys: set[str]) -> None:
        for key in sorted(keys):
            job = self.plan.demo_jobs[key]
            path = job.path(self.cache)
            if (path / "manifest.json").is_file():
                files = read_folder(path)
                try:
                    verify_files(files, path, "it is recorded again")
                except ChecksumError as e:
                    self.corrupt("demos", key, path, str(e))
                else:
                    self.demos_ready(key, files)
                    self.progress.advance("demos", key)
                    continue
            self.submit("demos", key, lambda job=job: self.record.remote(job, self.threads))

    def demos_ready(self, key: str, files) -> None:
        """Share the demo set with the workers and start the streams trained on it."""
        self.demo_ref[key] = self.ray.put(files)
        self.start_streams(self.streams_of.get(key, []))

    def _demos(self, key: str):
        if key not in self.local_demos:
            self.local_demos[key] = load_demo_set(self.plan.demo_jobs[key].path(self.cache))
        return self.local_demos[key]

    # streams ---------------------------------------------------------------------------
    def stream_path(self, job: StreamJob) -> Path:
        m = n_samples(job, self._demos(job.demos.key)) if job.epochs else None
        return job.path(m, self.cache)

    def start_streams(self, jobs: list[StreamJob]) -> None:
        for job in jobs:  # each job once: called when its demo set becomes ready
            path = self.stream_path(job)
            if path.is_file():
                blob = path.read_bytes()
                try:
                    verify_checkpoint(blob, path)
                except CheckpointError as e:
                    self.corrupt("stream", job.id, path, str(e))
                else:
                    self.stream_ref[job.id] = self.ray.put(blob)
                    self.log("stream_cached", job.id, path=str(path))
                    self.progress.advance("streams", job.id)
                    continue
            self.submit("streams", job.id, lambda job=job: self.train.remote(job, self.demo_ref[job.demos.key],
                                                                             self.threads))

    # cells -------------------------------------------------------------------------------
    def cell_blocker(self, cell: Cell) -> str | None:
        """Why a cell cannot run: the failed artefact it needs, if any."""
        if cell.demos.key in self.failed:
            return f"demos {cell.demos.key} failed:\n{self.failed[cell.demos.key]}"
        for skill in cell.streams:
            for job in skill:
                if job.id in self.failed:
                    return f"stream {job.choice.frame} (skill {job.choice.skill}) failed:\n{self.failed[job.id]}"
        return None

    def cell_ready(self, cell: Cell) -> bool:
        return cell.demos.key in self.demo_ref and all(j.id in self.stream_ref for s in cell.streams for j in s)

    def start_cell(self, cell: Cell) -> None:
        flat = [self.stream_ref[j.id] for s in cell.streams for j in s]
        self.submit("cells", cell, lambda: self.evaluate.remote(cell, self.threads, self.demo_ref[cell.demos.key],
                                                                *flat))

    # results --------------------------------------------------------------------------------
    def finish(self, ref) -> tuple[str, Any, Any] | None:
        """Write a finished task's artefact. None: the task failed and was started again."""
        kind, ident, t0, attempt, call = self.pending.pop(ref)
        try:
            out, checksum_seconds, worker_seconds = self.ray.get(ref)
            self.checksum_seconds += checksum_seconds
            if kind == "demos":  # what arrives is checked before it is written
                verify_files(out, self.plan.demo_jobs[ident].path(self.cache), "the task is run again")
            elif kind == "streams":
                verify_checkpoint(out[0], self.stream_path(self.plan.stream_jobs[ident]))
        except Exception as e:
            if attempt < self.retries:
                key = ident.key if kind == "cells" else ident
                self.log(RETRY_EVENT, key, kind=kind, attempt=attempt + 1, of=self.retries, error=_error_text(e))
                self.submit(kind, ident, call, attempt + 1)
                return None
            return kind, ident, e  # the task failed after its retries: record it, go on
        seconds = time.time() - t0
        if kind == "demos":
            job = self.plan.demo_jobs[ident]
            write_folder(out, job.path(self.cache))
            self.log("demos_recorded", ident, task=job.task.name, n=job.n, seconds=seconds,
                     checksum_seconds=checksum_seconds)
            rates.update_demo_rate(job, worker_seconds, self.cache)
            self.demos_ready(ident, out)
        elif kind == "streams":
            blob, info = out
            job = self.plan.stream_jobs[ident]
            path = write_file(blob, self.stream_path(job))
            self.stream_ref[ident] = self.ray.put(blob)
            self.log("stream_trained", ident, path=str(path), task=job.demos.task.name,
                     skill=job.choice.skill, frame=job.choice.frame, checksum_seconds=checksum_seconds, **info)
            rates.update_train_rate(job, info, self.cache)
        else:  # the worker's own time; ``waited`` adds the time queued behind other tasks
            prov = dict(self.provenance or {}, worker=out.pop("worker", None),
                        wall=dict(started=t0, finished=time.time(), eval_seconds=out.get("seconds"),
                                  waited=seconds, attempts=attempt + 1))
            m = write_cell(self.suite_dir, ident, out, out.get("seconds", seconds), prov)
            self.log("cell_done", ident.key, method=ident.method.label(), task=ident.task.name,
                     success=m["success"], episodes=m["episodes"], seconds=m["eval_seconds"], waited=seconds,
                     checksum_seconds=checksum_seconds)
            rates.update_eval_rates(ident, out, self.plan.suite.model, self.cache)
        return kind, ident, None


def _measured(fn):
    """``fn`` returning ``(its result, seconds it spent in msgbench.checksum, its own wall
    seconds)``: the worker's time, without the time queued behind other tasks."""

    @functools.wraps(fn)
    def call(*args):
        before, t0 = spent(), time.perf_counter()
        out = fn(*args)
        return out, spent() - before, time.perf_counter() - t0

    return call


def _evaluate_flat(cell: Cell, threads: int, demo_files, *stream_blobs):
    """Ray resolves only top-level object refs: the streams come flat, and are regrouped here."""
    it = iter(stream_blobs)
    grouped = [[next(it) for _ in skill] for skill in cell.streams]
    out = run_cell_job(cell, demo_files, grouped, threads)
    # where the episodes ran, and on what code: a checkout can change during a long run
    out["worker"] = dict(machine=machine(), packages=packages(), threads=threads, git=git_state())
    return out


class _Progress:
    """A rich progress display of demos, streams and cells (done / running / failed, ETA)."""

    def __init__(self, console, totals: dict[str, int], done_cells: int, enabled: bool, eta: Eta):
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                            TimeElapsedColumn(), TextColumn("ETA {task.fields[eta]}"),
                            console=console, disable=not enabled, transient=False)
        self.ids = {k: self.bar.add_task(k, total=v, eta="-:--:--") for k, v in totals.items()}
        self.bar.update(self.ids["cells"], completed=done_cells)
        self.failed = {k: 0 for k in totals}
        self.eta = eta

    def start(self, kind: str, ident) -> None:
        self.eta.start(kind, ident)

    def advance(self, kind: str, ident=None) -> None:
        self.eta.finish(kind, ident)
        self.bar.advance(self.ids[kind])

    def fail(self, kind: str, ident=None) -> None:
        self.eta.finish(kind, ident, failed=True)
        self.failed[kind] += 1
        self.bar.advance(self.ids[kind])

    def describe(self, running: dict[str, int]) -> None:
        left = self.eta.remaining()  # each row: until its kind and those before it are done
        for kind, tid in self.ids.items():
            extra = [f"{running.get(kind, 0)} running"] + ([f"{self.failed[kind]} failed"] if self.failed[kind] else [])
            self.bar.update(tid, description=f"{kind:8s} ({', '.join(extra)})", eta=left.text(format_clock, kind))


def _write_suite_json(plan: Plan, suite_dir: Path, prov: dict[str, Any]) -> None:
    """The suite as run, with the provenance of the run (``provenance``; rewritten at its end
    with the wall time)."""
    data = dict(plan.suite.model_dump(mode="json"), provenance=prov)
    write_file(json.dumps(data, indent=2).encode(), suite_dir / "suite.json")


def run_plan(plan: Plan, suite_dir: Path, *, workers: int | None = None, address: str | None = None,
             threads: int | None = None, cache: Path | None = None, console=None,
             progress: bool = True, command: str | None = None) -> RunSummary:
    """Run every cell of ``plan`` that is not done yet, writing results under ``suite_dir``.
    ``command``: the command line that chose the cells, recorded with each one."""
    import ray
    from rich.console import Console

    console = console or Console()
    cpus = os.cpu_count() or 1
    workers = workers or cpus
    if threads is None:  # one worker may use every core
        threads = max(1, cpus // workers) if not address else 1
    suite_dir = Path(suite_dir)
    suite_dir.mkdir(parents=True, exist_ok=True)
    log = EventLog(suite_dir, uuid.uuid4().hex[:8])
    t0 = time.time()
    checksum_t0 = spent()
    prov = dict(provenance(), command=command)
    run_info = dict(id=log.run_id, started=t0, workers=workers, threads=threads, address=address)
    _write_suite_json(plan, suite_dir, dict(prov, run=run_info))
    status = {c.key: cell_status(suite_dir, c.key) for c in plan.cells}
    for c in plan.cells:
        if status[c.key] == CORRUPT:  # damaged results: logged, removed, evaluated again
            try:
                verify_cell(suite_dir, c.key, plan.suite.name)
            except ChecksumError as e:
                log("cell_corrupt", c.key, method=c.method.label(), task=c.task.name, error=str(e))
            _remove(cell_dir(suite_dir, c.key))
    todo = [c for c in plan.cells if status[c.key] != DONE]
    skipped = len(plan.cells) - len(todo)
    streams = {j.id: j for c in todo for s in c.streams for j in s}
    demo_keys = {c.demos.key for c in todo}
    totals = dict(demos=len(demo_keys), streams=len(streams), cells=len(plan.cells))
    eta = Eta.for_run(plan, todo, [plan.demo_jobs[k] for k in sorted(demo_keys)], list(streams.values()),
                      rates.load_rates(cache), workers, cache)
    if progress and not console.is_terminal:  # a log or a pipe: plain lines, no live display
        bar = PlainProgress(lambda line: console.print(line, markup=False, highlight=False, soft_wrap=True),
                            totals, skipped, eta=eta)
    else:
        bar = _Progress(console, totals, skipped, progress, eta)
    log("run_start", plan.suite.name, cells=len(plan.cells), todo=len(todo), workers=workers, threads=threads,
        address=address)
    done = failed = 0
    try:
        _init_ray(workers, address)  # inside: a Ctrl-C while Ray starts is recorded too
        with bar.bar:
            d = _Driver(plan, suite_dir, cache, threads, plan.suite.run.max_retries, log, bar,
                        list(streams.values()), prov)
            d.start_demos(demo_keys)
            waiting = list(todo)
            while waiting or d.pending:
                still = []
                for cell in waiting:
                    why = d.cell_blocker(cell)
                    if why is not None:
                        write_failure(suite_dir, cell, "dependency", why)
                        log("cell_failed", cell.key, method=cell.method.label(), task=cell.task.name, error=why)
                        bar.fail("cells", cell)
                        failed += 1
                    elif d.cell_ready(cell):
                        d.start_cell(cell)
                    else:
                        still.append(cell)
                waiting = still
                running = {}
                for kind, *_ in d.pending.values():
                    running[kind] = running.get(kind, 0) + 1
                bar.describe(running)
                if not d.pending:
                    if waiting:  # nothing runs and nothing can start: a planning bug, not a hang
                        raise RuntimeError(f"{len(waiting)} cells wait on artefacts that nobody makes")
                    break
                ready, _ = ray.wait(list(d.pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    finished = d.finish(ref)
                    if finished is None:  # started again
                        continue
                    kind, ident, err = finished
                    if err is None:
                        bar.advance(kind, ident)
                        done += kind == "cells"
                        continue
                    text = _error_text(err)
                    bar.fail(kind, ident)
                    if kind == "cells":
                        write_failure(suite_dir, ident, "evaluate", text)
                        log("cell_failed", ident.key, method=ident.method.label(), task=ident.task.name, error=text)
                        failed += 1
                    else:
                        d.failed[ident] = text
                        log(f"{kind}_failed", ident, error=text)
    except KeyboardInterrupt:
        for ref in list(d.pending) if "d" in locals() else []:
            ray.cancel(ref, force=True)
        log("run_interrupted", plan.suite.name)
        raise
    finally:
        ray.shutdown()
        # the cells were verified at the start or just written
        collect_table(suite_dir, plan, verify=False).to_parquet(suite_dir / "table.parquet", index=False)
    seconds = time.time() - t0
    checksums = dict(driver=spent() - checksum_t0, workers=d.checksum_seconds if "d" in locals() else 0.0)
    log("run_end", plan.suite.name, done=done, failed=failed, seconds=seconds, checksum_seconds=checksums)
    _write_suite_json(plan, suite_dir, dict(prov, run=dict(run_info, finished=time.time(), seconds=seconds,
                                                           done=done, failed=failed, checksum_seconds=checksums)))
    return RunSummary(len(plan.cells), done, failed, skipped, seconds, workers, threads)
