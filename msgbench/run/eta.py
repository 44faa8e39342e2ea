"""The time left of a run, from the measured rates and what has finished so far.

Each job of the run (a demo set, a stream, a cell) starts with its expected seconds: the
cost :func:`msgbench.run.rates.estimate` gives it on one worker, the figure ``msgbench
validate`` adds up. What the run measures then corrects it:

- **Correction.** A finished job that had a rate gives the ratio of its measured seconds
  to its expected ones. The expectations of the jobs left are multiplied by the ratio
  (summed seconds over summed seconds) of the finished jobs of their kind, or of all kinds
  while none of theirs has finished, or 1 while nothing has; the factor is held within
  :data:`FACTOR_BOUNDS`. Jobs twice as slow as rated (two runs sharing the cores) make the
  rest count twice their rate once the first of them finishes. Where the finished jobs of
  a kind took longer than even the largest factor explains, the rest is a fixed cost per
  job the rates do not see (a worker process starting, a simulator built, checkpoints
  loaded; it dominates jobs of a few seconds): the mean of it is added to each job of
  that kind left, so a large job is not scaled up by small jobs' start-up time.
- **Running jobs.** A running job has ``max(expected - elapsed, OVERRUN_LEFT * expected)``
  left (``expected`` corrected). It counts down while it runs; once it passes
  ``1 - OVERRUN_LEFT`` of its expectation it is late and stays at ``OVERRUN_LEFT`` of its
  expectation until it ends: never negative, never growing with the wall time.
- **No rate.** A job without a rate (not measured yet, or an epoch budget whose step count
  is known only once its demos exist) counts the mean measured seconds of the finished
  jobs of its kind; while none has finished it is unknown, left out of the sum, and the
  ETA is a lower bound (``>= 12m 00s``); ``?`` where the known part is under a second.

The seconds of a kind are its jobs' seconds left over the workers, but no less than its
longest job; the run's ETA adds up the kinds (demos, then streams, then cells), as
``validate`` does. Only ``workers`` jobs run at a time: a job submitted while they are
busy waits in a queue and starts (its elapsed time counts from then) when one finishes;
one that ends while still queued here (the workers took the jobs in another order) is
measured from its submission.
The expectations are taken once, at the start of the run, from the rates stored then.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from msgbench.run import rates as rates_mod

KINDS = ("demos", "streams", "cells")
OVERRUN_LEFT = 0.1  # a job past its expectation has this share of it left, until it ends
FACTOR_BOUNDS = (0.25, 4.0)  # measured / expected seconds, as applied to the jobs left


def job_key(ident: Any) -> str:
    """A job's name: demo sets by their key, streams by their id, cells by their key."""
    if isinstance(ident, str):
        return ident
    key = getattr(ident, "key", None)
    return key if isinstance(key, str) else str(ident)


@dataclasses.dataclass
class _Job:
    kind: str
    expected: float | None  # seconds on one worker from the rates; None: no rate
    likely_cached: bool = False  # its artefact is on disk: counts nothing unless it is started
    submitted: float | None = None
    started: float | None = None  # when a worker took it (a queued job has none)


@dataclasses.dataclass(frozen=True)
class Remaining:
    """The time left: ``seconds`` in all and per kind, and per kind the jobs whose time is
    unknown and whether some job's time is known."""

    seconds: float
    stages: dict[str, float]
    unknown: dict[str, int]
    known: dict[str, bool]

    @property
    def lower_bound(self) -> bool:
        return any(self.unknown.values())

    def text(self, fmt: Callable[[float], str], upto: str | None = None) -> str:
        """``fmt(seconds)``; ``>= fmt(seconds)`` where some job's time is unknown; ``?`` where
        some is unknown and the known ones add up to under a second. ``upto``: the time
        until the jobs of that kind and the kinds before it are done (default: the run)."""
        kinds = KINDS if upto is None else KINDS[:KINDS.index(upto) + 1]
        unknown = any(self.unknown.get(k) for k in kinds)
        seconds = sum(self.stages.get(k, 0.0) for k in kinds)
        if unknown and (seconds < 1 or not any(self.known.get(k) for k in kinds)):
            return "?"
        return (">= " if unknown else "") + fmt(seconds)


class Eta:
    """The jobs of a run, what they are expected to cost, and what they cost so far.

    Args:
        expected: per (kind, job key), the expected seconds on one worker, or None where
            there is no rate.
        workers: jobs that run at once.
        clock: seconds, monotonic (for tests).
        likely_cached: (kind, job key) of jobs whose artefact is on disk already: they
            count no time unless they are started after all.
    """

    def __init__(self, expected: dict[tuple[str, str], float | None], workers: int,
                 clock: Callable[[], float] = time.monotonic, likely_cached: Iterable[tuple[str, str]] = ()):
        self.workers, self.clock = max(1, int(workers)), clock
        cached = set(likely_cached)
        self.jobs: dict[tuple[str, str], _Job] = {
            (kind, key): _Job(kind, None if e is None else float(e), (kind, key) in cached)
            for (kind, key), e in expected.items()}
        self.queue: list[tuple[str, str]] = []  # submitted, waiting for a worker, oldest first
        self.running: set[tuple[str, str]] = set()
        # finished jobs that ran here: (kind, measured seconds, expected seconds or None)
        self.measured: list[tuple[str, float, float | None]] = []

    # ---------------------------------------------------------------- building one
    @classmethod
    def for_run(cls, plan, cells, demo_jobs, stream_jobs, rates: dict[str, Any], workers: int,
                cache: Path | None = None, clock: Callable[[], float] = time.monotonic) -> Eta:
        """The jobs of a run: the cells to run and the demo sets and streams they need, each
        with its own :func:`rates.estimate` on one worker. Demo sets and streams (of a fixed
        step count) whose files exist count as cached; the runner checks them as it goes."""
        expected: dict[tuple[str, str], float | None] = {}
        cached = []

        def one(kind, key, *jobs):
            est = rates_mod.estimate(plan, *jobs, rates, workers=1)
            expected[(kind, key)] = None if est["missing"] else est["seconds"]

        for job in demo_jobs:
            one("demos", job.key, [], [job], [])
            if (job.path(cache) / "manifest.json").is_file():
                cached.append(("demos", job.key))
        for job in stream_jobs:
            one("streams", job.id, [], [], [job])
            if job.epochs is None and job.path(None, cache).is_file():
                cached.append(("streams", job.id))
        for cell in cells:
            one("cells", cell.key, [cell], [], [])
        return cls(expected, workers, clock, cached)

    @classmethod
    def of_counts(cls, counts: dict[str, int], workers: int = 1, clock: Callable[[], float] = time.monotonic) -> Eta:
        """Jobs known only by their number per kind, none with a rate."""
        return cls({(k, f"{k}-{i}"): None for k, n in counts.items() for i in range(int(n))}, workers, clock)

    # ---------------------------------------------------------------- what the runner reports
    def start(self, kind: str, ident: Any) -> None:
        """A job was submitted (or submitted again, after a failed attempt: its time restarts)."""
        key = (kind, job_key(ident))
        job = self.jobs.setdefault(key, _Job(kind, None))
        self._drop(key)
        job.likely_cached, job.submitted, job.started = False, self.clock(), None
        self.queue.append(key)
        self._fill()

    def finish(self, kind: str, ident: Any = None, failed: bool = False) -> None:
        """A job ended (done, failed, or found cached). Without ``ident``: the oldest running
        job of ``kind``, else the oldest queued, else one not submitted."""
        key = self._find(kind) if ident is None else (kind, job_key(ident))
        job = self.jobs.pop(key, None) if key is not None else None
        if job is None:
            return
        was_running = key in self.running
        self._drop(key)
        if job.submitted is not None and not failed:
            began = job.started if was_running else job.submitted  # queued here, yet it ran
            self.measured.append((kind, self.clock() - began, job.expected))
        self._fill()

    def _find(self, kind: str) -> tuple[str, str] | None:
        running = sorted((self.jobs[k].started, k) for k in self.running if k[0] == kind)
        if running:
            return running[0][1]
        queued = [k for k in self.queue if k[0] == kind]
        return queued[0] if queued else next((k for k in self.jobs if k[0] == kind), None)

    def _drop(self, key: tuple[str, str]) -> None:
        self.running.discard(key)
        if key in self.queue:
            self.queue.remove(key)

    def _fill(self) -> None:
        """Queued jobs take the free workers, oldest first."""
        now = self.clock()
        while self.queue and len(self.running) < self.workers:
            key = self.queue.pop(0)
            self.jobs[key].started = now
            self.running.add(key)

    # ---------------------------------------------------------------- the estimate
    def correction(self, kind: str) -> tuple[float, float]:
        """``(factor, seconds)``: a job of ``kind`` with a rate counts ``factor * expected +
        seconds``. The factor: measured over expected seconds of the finished jobs with a
        rate, of ``kind`` or, while none of ``kind`` has finished, of all kinds (1 while none
        has), bounded; the seconds: per finished job of ``kind``, the mean of what the
        bounded factor leaves unexplained (0 where it explains it all)."""
        rated = [(k, m, e) for k, m, e in self.measured if e is not None and e > 0]
        mine = [(m, e) for k, m, e in rated if k == kind]
        pool = mine or [(m, e) for _, m, e in rated]
        if not pool:
            return 1.0, 0.0
        measured, expected = sum(m for m, _ in pool), sum(e for _, e in pool)
        factor = min(max(measured / expected, FACTOR_BOUNDS[0]), FACTOR_BOUNDS[1])
        fixed = max(0.0, (measured - factor * expected) / len(mine)) if mine else 0.0
        return factor, fixed

    def factor(self, kind: str) -> float:
        return self.correction(kind)[0]

    def mean_measured(self, kind: str) -> float | None:
        seconds = [m for k, m, _ in self.measured if k == kind]
        return sum(seconds) / len(seconds) if seconds else None

    def job_left(self, key: tuple[str, str], _kind: tuple | None = None) -> float | None:
        """Seconds left of one job (None: unknown)."""
        job = self.jobs[key]
        if job.likely_cached:
            return 0.0
        (factor, fixed), mean = _kind or (self.correction(job.kind), self.mean_measured(job.kind))
        if job.expected is not None:
            expected = factor * job.expected + fixed
        elif mean is not None:
            expected = mean
        else:
            return None
        if key in self.running:
            return max(expected - (self.clock() - job.started), OVERRUN_LEFT * expected)
        return expected

    def remaining(self) -> Remaining:
        """The time left now (jobs found cached count nothing and are not "known")."""
        stages, unknown, known = {}, {}, {}
        for kind in KINDS:
            per_kind = (self.correction(kind), self.mean_measured(kind))  # once per kind, not per job
            keys = [k for k in self.jobs if k[0] == kind]
            left = [self.job_left(k, per_kind) for k in keys]
            sure = [s for s in left if s is not None]
            unknown[kind] = len(left) - len(sure)
            known[kind] = any(s is not None and not self.jobs[k].likely_cached for k, s in zip(keys, left))
            stages[kind] = max(sum(sure) / self.workers, max(sure, default=0.0))
        return Remaining(sum(stages.values()), stages, unknown, known)
