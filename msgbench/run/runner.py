"""Run a suite's plan: demos -> streams -> cells, each artefact once, resumable.

The driver owns every file. Workers get their inputs as bytes through Ray's object
store and return their artefacts as bytes, so no shared filesystem is assumed; the
driver writes each one atomically (a temporary name, then a rename). A rerun skips
whatever is already written, so ``kill -9`` loses only the work in flight.

Every artefact is verified against its SHA-256 when the driver reads it from its cache or
receives it from a worker; a damaged cache entry or cell is logged (``*_corrupt``),
removed and made again, never reused. Failed tasks are retried by the driver, not by Ray,
so that each retry is logged (``retry``, with the error that caused it).

Each job kind has one handler (:class:`_Demos`, :class:`_Streams`, :class:`_Cells`): what
is cached, how a job starts, what is checked when it returns, where it is written, and
what its failure means. The stages a worker runs and the executor that runs them (Ray, or
this process) are passed in (:class:`Stages`, ``run.executor``).
"""

from __future__ import annotations

import abc
import dataclasses
import functools
import heapq
import itertools
import json
import os
import re
import shutil
import time
import traceback
import uuid
from collections.abc import Callable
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
from msgbench.run.executor import RayExecutor
from msgbench.run.progress import LiveProgress, PlainProgress
from msgbench.run.results import EventLog, write_cell, write_failure
from msgbench.run.stages import n_samples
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


@dataclasses.dataclass(frozen=True)
class Stages:
    """What a worker runs for each job kind (``run.stages``); a test may wrap one."""

    record: Callable = stages.run_demo_job  # (DemoJob, threads) -> demo set files
    train: Callable = stages.run_stream_job  # (StreamJob, demo files, threads[, held-out files]) -> (bytes, info)
    evaluate: Callable = stages.run_cell_job  # (Cell, demo files, streams' bytes per skill, threads) -> rows


def _error_text(e: BaseException) -> str:
    """The error with its traceback, as plain text: a Ray error carries the remote one
    (coloured for terminals); an error raised in this process gets its own."""
    text = str(e)
    if 'File "' not in text and e.__traceback__ is not None:
        text = "".join(traceback.format_exception(e))
    return re.sub(r"\x1b\[[0-9;]*m", "", text).strip() or repr(e)


def _remove(path: Path) -> None:
    """Remove a damaged cache entry (a folder or a file), so that nothing reuses it."""
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists():
        path.unlink()


@dataclasses.dataclass
class _Finished:
    """What came back from a job, with its timing: ``t0`` when it was submitted, ``seconds``
    since then (queueing included), ``worker_seconds`` its own, ``checksum_seconds`` its
    time in msgbench.checksum, ``attempt`` (0: the first)."""

    out: Any
    t0: float
    seconds: float
    worker_seconds: float
    checksum_seconds: float
    attempt: int


class _Handler(abc.ABC):
    """One job kind's rules; the driver calls these and branches on no kind."""

    kind = ""

    def __init__(self, driver: _Driver):
        self.d = driver

    def key(self, ident: Any) -> str:
        return ident

    def check(self, ident: Any, out: Any) -> None:
        """Verify what a worker returned before it is written (raise: the job failed)."""

    @abc.abstractmethod
    def store(self, ident: Any, done: _Finished) -> None:
        """Write a finished job's artefact and log it."""

    def fail(self, ident: Any, text: str) -> None:
        """A job failed after its retries: what needs its artefact fails with it."""
        self.d.failed[ident] = text
        self.d.log(f"{self.kind}_failed", ident, error=text)


class _Demos(_Handler):
    kind = "demos"

    def start(self, keys: set[str]) -> None:
        d = self.d
        for key in sorted(keys):
            job = d.plan.demo_jobs[key]
            path = job.path(d.cache)
            if (path / "manifest.json").is_file():
                files = read_folder(path)
                try:
                    verify_files(files, path, "it is recorded again")
                except ChecksumError as e:
                    d.corrupt(self.kind, key, path, str(e))
                else:
                    self.ready(key, files)
                    d.progress.advance(self.kind, key)
                    continue
            d.submit(self, key, lambda job=job: d.record(job, d.threads))

    def ready(self, key: str, files) -> None:
        """Share the demo set with the workers and start the streams that needed it last."""
        d = self.d
        d.demo_ref[key] = d.executor.put(files)
        d.streams.start([j for j in d.streams_of.get(key, []) if all(k in d.demo_ref for k in j.demo_keys)])

    def check(self, key: str, out) -> None:
        verify_files(out, self.d.plan.demo_jobs[key].path(self.d.cache), "the task is run again")

    def store(self, key: str, done: _Finished) -> None:
        d, job = self.d, self.d.plan.demo_jobs[key]
        write_folder(done.out, job.path(d.cache))
        d.log("demos_recorded", key, task=job.task.name, n=job.n, seconds=done.seconds,
              checksum_seconds=done.checksum_seconds)
        rates.update_demo_rate(job, done.worker_seconds, d.cache)
        self.ready(key, done.out)


class _Streams(_Handler):
    kind = "streams"

    def path(self, job: StreamJob) -> Path:
        m = n_samples(job, self.d.local_demos(job.demos.key)) if job.epochs else None
        return job.path(m, self.d.cache)

    def start(self, jobs: list[StreamJob]) -> None:
        d = self.d
        for job in jobs:  # each job once: called when the last of its demo sets becomes ready
            path = self.path(job)
            if path.is_file():
                blob = path.read_bytes()
                try:
                    verify_checkpoint(blob, path)
                except CheckpointError as e:
                    d.corrupt("stream", job.id, path, str(e))
                else:
                    d.stream_ref[job.id] = d.executor.put(blob)
                    d.log("stream_cached", job.id, path=str(path))
                    d.progress.advance(self.kind, job.id)
                    continue
            # the held-out demos only for a stream that stops early: a 3-argument stage still serves the rest
            held = (d.demo_ref[job.held_out.key],) if job.held_out else ()
            d.submit(self, job.id, lambda job=job, held=held: d.train(job, d.demo_ref[job.demos.key], d.threads,
                                                                      *held))

    def check(self, ident: str, out) -> None:
        verify_checkpoint(out[0], self.path(self.d.plan.stream_jobs[ident]))

    def store(self, ident: str, done: _Finished) -> None:
        d, job = self.d, self.d.plan.stream_jobs[ident]
        blob, info = done.out
        path = write_file(blob, self.path(job))
        d.stream_ref[ident] = d.executor.put(blob)
        d.log("stream_trained", ident, path=str(path), task=job.demos.task.name, skill=job.choice.skill,
              frame=job.choice.frame, checksum_seconds=done.checksum_seconds, **info)
        rates.update_train_rate(job, info, d.cache)


class _Cells(_Handler):
    kind = "cells"

    def __init__(self, driver: _Driver):
        super().__init__(driver)
        self.done = self.failures = 0

    def key(self, cell: Cell) -> str:
        return cell.key

    def blocker(self, cell: Cell) -> str | None:
        """Why a cell cannot run: the failed artefact it needs, if any."""
        failed = self.d.failed
        if cell.demos.key in failed:
            return f"demos {cell.demos.key} failed:\n{failed[cell.demos.key]}"
        for skill in cell.streams:
            for job in skill:
                if job.held_out is not None and job.held_out.key in failed:
                    return f"held-out demos {job.held_out.key} failed:\n{failed[job.held_out.key]}"
                if job.id in failed:
                    return f"stream {job.choice.frame} (skill {job.choice.skill}) failed:\n{failed[job.id]}"
        return None

    def start_ready(self, waiting: list[Cell]) -> list[Cell]:
        """Start every waiting cell whose artefacts are there, fail those whose artefacts
        failed; the cells still waiting."""
        d, still = self.d, []
        for cell in waiting:
            why = self.blocker(cell)
            if why is not None:
                self.record_failure(cell, "dependency", why)
                d.progress.fail(self.kind, cell)
            elif cell.demos.key in d.demo_ref and all(j.id in d.stream_ref for s in cell.streams for j in s):
                flat = [d.stream_ref[j.id] for s in cell.streams for j in s]
                d.submit(self, cell, lambda cell=cell, flat=flat: d.evaluate(cell, d.threads,
                                                                            d.demo_ref[cell.demos.key], *flat))
            else:
                still.append(cell)
        return still

    def store(self, cell: Cell, done: _Finished) -> None:
        d, out = self.d, done.out
        # the worker's own time; ``waited`` adds the time queued behind other tasks
        prov = dict(d.provenance or {}, worker=out.pop("worker", None),
                    wall=dict(started=done.t0, finished=time.time(), eval_seconds=out.get("seconds"),
                              waited=done.seconds, attempts=done.attempt + 1))
        m = write_cell(d.suite_dir, cell, out, out.get("seconds", done.seconds), prov)
        d.log("cell_done", cell.key, method=cell.method.label(), task=cell.task.name, success=m["success"],
              episodes=m["episodes"], seconds=m["eval_seconds"], waited=done.seconds,
              checksum_seconds=done.checksum_seconds)
        rates.update_eval_rates(cell, out, d.plan.suite.model, d.cache)
        self.done += 1

    def fail(self, cell: Cell, text: str) -> None:
        self.record_failure(cell, "evaluate", text)

    def record_failure(self, cell: Cell, stage: str, text: str) -> None:
        write_failure(self.d.suite_dir, cell, stage, text)
        self.d.log("cell_failed", cell.key, method=cell.method.label(), task=cell.task.name, error=text)
        self.failures += 1


# Which ready job starts first when a worker is free: demo sets (everything waits on
# them), then cells (whose streams exist), then streams; within a kind, the suite's order
# (task, demo count, seed, method). So a run cut short leaves whole cells of its first
# tasks, not a stream of every task and no cell.
URGENCY = {"demos": 0, "cells": 1, "streams": 2}


class _Driver:
    """Queues each job once its inputs exist, starts the most urgent as workers come free
    (:data:`URGENCY`), and takes each result as it comes."""

    def __init__(self, plan: Plan, suite_dir: Path, cache: Path | None, threads: int, log: EventLog, progress,
                 streams: list[StreamJob], executor, stage_fns: Stages, provenance: dict[str, Any] | None = None):
        self.plan, self.suite_dir, self.cache, self.threads = plan, suite_dir, cache, threads
        self.log, self.progress, self.executor, self.provenance = log, progress, executor, provenance
        self.retries = plan.suite.run.max_retries
        # demo recording gets a fresh worker process each, so no simulator state leaks;
        # an evaluation worker lives on and keeps its envs for its next cell (stages.EnvPool)
        self.record = executor.remote(_measured(stage_fns.record), fresh=True)
        self.train = executor.remote(_measured(stage_fns.train))
        self.evaluate = executor.remote(_measured(functools.partial(_evaluate_flat, stage_fns.evaluate)))
        self.demos, self.streams, self.cells = _Demos(self), _Streams(self), _Cells(self)
        self.checksum_seconds = 0.0  # the workers' time in msgbench.checksum, summed
        self.demo_ref: dict[str, Any] = {}
        self.stream_ref: dict[str, Any] = {}
        self.failed: dict[str, str] = {}  # demo key or stream id -> error
        self.pending: dict[Any, tuple[_Handler, Any, float, int, Any]] = {}  # ref -> handler, ident, t0, attempt, call
        self.queued: list[tuple] = []  # a heap: (urgency, order, n, handler, ident, call, attempt, queued at)
        self.order: dict[tuple[str, str], int] = {}  # (kind, key) -> the first cell's index that needs it
        self._n = itertools.count()  # ties: first queued, first started
        self._demo_sets: dict[str, Any] = {}
        self.streams_of: dict[str, list[StreamJob]] = {}  # demo key -> the streams trained on it
        for job in streams:
            for key in job.demo_keys:
                self.streams_of.setdefault(key, []).append(job)

    def run(self, demo_keys: set[str], cells: list[Cell]) -> None:
        for i, cell in enumerate(cells):
            self.order.setdefault(("cells", cell.key), i)
            self.order.setdefault(("demos", cell.demos.key), i)
            for job in (j for skill in cell.streams for j in skill):
                self.order.setdefault(("streams", job.id), i)
                for key in job.demo_keys:
                    self.order.setdefault(("demos", key), i)
        self.demos.start(demo_keys)
        waiting = list(cells)
        while True:
            waiting = self.cells.start_ready(waiting)
            self._start_queued()
            running: dict[str, int] = {}
            for handler, *_ in self.pending.values():
                running[handler.kind] = running.get(handler.kind, 0) + 1
            self.progress.describe(running)
            if not self.pending:
                if waiting:  # nothing runs and nothing can start: a planning bug, not a hang
                    raise RuntimeError(f"{len(waiting)} cells wait on artefacts that nobody makes")
                return
            for ref in self.executor.wait(list(self.pending), timeout=1.0):
                self.finish(ref)

    def submit(self, handler: _Handler, ident: Any, call, attempt: int = 0) -> None:
        """Queue ``call()`` (an executor submission) as attempt ``attempt`` of a job; it
        starts when a worker is free and no more urgent job waits."""
        rank = (URGENCY[handler.kind], self.order.get((handler.kind, handler.key(ident)), len(self.order)))
        heapq.heappush(self.queued, (*rank, next(self._n), handler, ident, call, attempt, time.time()))

    def _start_queued(self) -> None:
        """Start queued jobs, most urgent first, while the executor has free slots: the
        executor's own queue stays empty, so the order here is the order they run in."""
        while self.queued and len(self.pending) < self.executor.slots():
            *_, handler, ident, call, attempt, t0 = heapq.heappop(self.queued)
            self.pending[call()] = (handler, ident, t0, attempt, call)
            self.progress.start(handler.kind, ident)

    def finish(self, ref) -> None:
        """Take a finished job: write its artefact, start it again, or record its failure."""
        handler, ident, t0, attempt, call = self.pending.pop(ref)
        try:
            out, checksum_seconds, worker_seconds = self.executor.get(ref)
            self.checksum_seconds += checksum_seconds
            handler.check(ident, out)  # what arrives is checked before it is written
        except Exception as e:
            if attempt < self.retries:
                self.log(RETRY_EVENT, handler.key(ident), kind=handler.kind, attempt=attempt + 1, of=self.retries,
                         error=_error_text(e))
                self.submit(handler, ident, call, attempt + 1)
                return
            handler.fail(ident, _error_text(e))  # failed after its retries: recorded, and the run goes on
            self.progress.fail(handler.kind, ident)
            return
        handler.store(ident, _Finished(out, t0, time.time() - t0, worker_seconds, checksum_seconds, attempt))
        self.progress.advance(handler.kind, ident)

    def cancel(self) -> None:
        for ref in list(self.pending):
            self.executor.cancel(ref)

    def corrupt(self, kind: str, ident: str, path: Path, error: str) -> None:
        """A damaged cache entry: logged with the file it names, removed, made again."""
        self.log(f"{kind}_corrupt", ident, path=str(path), error=error)
        _remove(path)

    def local_demos(self, key: str):
        if key not in self._demo_sets:
            self._demo_sets[key] = load_demo_set(self.plan.demo_jobs[key].path(self.cache))
        return self._demo_sets[key]


def _measured(fn):
    """``fn`` returning ``(its result, seconds it spent in msgbench.checksum, its own wall
    seconds)``: the worker's time, without the time queued behind other tasks."""

    @functools.wraps(fn)
    def call(*args):
        before, t0 = spent(), time.perf_counter()
        out = fn(*args)
        return out, spent() - before, time.perf_counter() - t0

    return call


def _evaluate_flat(evaluate, cell: Cell, threads: int, demo_files, *stream_blobs):
    """Ray resolves only top-level object refs: the streams come flat, and are regrouped here."""
    it = iter(stream_blobs)
    grouped = [[next(it) for _ in skill] for skill in cell.streams]
    out = evaluate(cell, demo_files, grouped, threads)
    # where the episodes ran, and on what code: a checkout can change during a long run
    out["worker"] = dict(machine=machine(), packages=packages(), threads=threads, git=git_state())
    return out


def _write_suite_json(plan: Plan, suite_dir: Path, prov: dict[str, Any]) -> None:
    """The suite as run, with the provenance of the run (``provenance``; rewritten at its end
    with the wall time)."""
    data = dict(plan.suite.model_dump(mode="json"), provenance=prov)
    write_file(json.dumps(data, indent=2).encode(), suite_dir / "suite.json")


def _cells_to_run(plan: Plan, suite_dir: Path, log: EventLog) -> list[Cell]:
    """The cells not done yet; damaged results are logged, removed and evaluated again."""
    status = {c.key: cell_status(suite_dir, c.key) for c in plan.cells}
    for c in plan.cells:
        if status[c.key] == CORRUPT:
            try:
                verify_cell(suite_dir, c.key, plan.suite.name)
            except ChecksumError as e:
                log("cell_corrupt", c.key, method=c.method.label(), task=c.task.name, error=str(e))
            _remove(cell_dir(suite_dir, c.key))
    return [c for c in plan.cells if status[c.key] != DONE]


def _display(console, progress: bool, totals: dict[str, int], skipped: int, eta: Eta):
    """Plain lines where the output is a log or a pipe, else the live display."""
    if progress and not console.is_terminal:
        write = lambda line: console.print(line, markup=False, highlight=False, soft_wrap=True)  # noqa: E731
        return PlainProgress(write, totals, skipped, eta=eta)
    return LiveProgress(console, totals, skipped, progress, eta)


def run_plan(plan: Plan, suite_dir: Path, *, workers: int | None = None, address: str | None = None,
             threads: int | None = None, cache: Path | None = None, console=None,
             progress: bool = True, command: str | None = None, stage_fns: Stages | None = None,
             executor=None) -> RunSummary:
    """Run every cell of ``plan`` that is not done yet, writing results under ``suite_dir``.

    ``command``: the command line that chose the cells, recorded with each one.
    ``stage_fns``: what the workers run (default: ``run.stages``). ``executor``: where
    they run (default: a :class:`~msgbench.run.executor.RayExecutor` of ``workers``, or
    the cluster at ``address``); it is shut down at the end.
    """
    from rich.console import Console

    console = console or Console()
    cpus = os.cpu_count() or 1
    workers = workers or cpus
    if threads is None:  # one worker may use every core
        threads = max(1, cpus // workers) if not address else 1
    suite_dir = Path(suite_dir)
    suite_dir.mkdir(parents=True, exist_ok=True)
    log = EventLog(suite_dir, uuid.uuid4().hex[:8])
    t0, checksum_t0 = time.time(), spent()
    prov = dict(provenance(), command=command)
    run_info = dict(id=log.run_id, started=t0, workers=workers, threads=threads, address=address)
    _write_suite_json(plan, suite_dir, dict(prov, run=run_info))
    todo = _cells_to_run(plan, suite_dir, log)
    skipped = len(plan.cells) - len(todo)
    streams = {j.id: j for c in todo for s in c.streams for j in s}
    demo_keys = {c.demos.key for c in todo} | {k for j in streams.values() for k in j.demo_keys}
    totals = dict(demos=len(demo_keys), streams=len(streams), cells=len(plan.cells))
    eta = Eta.for_run(plan, todo, [plan.demo_jobs[k] for k in sorted(demo_keys)], list(streams.values()),
                      rates.load_rates(cache), workers, cache)
    bar = _display(console, progress, totals, skipped, eta)
    log("run_start", plan.suite.name, cells=len(plan.cells), todo=len(todo), workers=workers, threads=threads,
        address=address)
    driver = None
    try:
        executor = executor or RayExecutor(workers, address)  # inside: a Ctrl-C while Ray starts is recorded
        with bar.bar:
            driver = _Driver(plan, suite_dir, cache, threads, log, bar, list(streams.values()), executor,
                             stage_fns or Stages(), prov)
            driver.run(demo_keys, todo)
    except KeyboardInterrupt:
        if driver is not None:
            driver.cancel()
        log("run_interrupted", plan.suite.name)
        raise
    finally:
        if executor is not None:
            executor.shutdown()
        # the cells were verified at the start or just written
        collect_table(suite_dir, plan, verify=False).to_parquet(suite_dir / "table.parquet", index=False)
    done, failed = driver.cells.done, driver.cells.failures
    seconds = time.time() - t0
    checksums = dict(driver=spent() - checksum_t0, workers=driver.checksum_seconds)
    log("run_end", plan.suite.name, done=done, failed=failed, seconds=seconds, checksum_seconds=checksums)
    _write_suite_json(plan, suite_dir, dict(prov, run=dict(run_info, finished=time.time(), seconds=seconds,
                                                           done=done, failed=failed, checksum_seconds=checksums)))
    return RunSummary(len(plan.cells), done, failed, skipped, seconds, workers, threads)
