"""Plain progress lines for a run whose output is not a terminal (a log file, a pipe).

A live display writes nothing useful to a file, so a run that is not in a terminal
prints one line at every finished job (a demo set, a stream or a cell, done or failed)
and at least once a ``every`` seconds in between::

    [  312 s] cells 3/6 (1 failed): demos 1/1, streams 4/4, cells 3/6 (2 running), 1 failed; ETA 5m 10s

The ETA is :class:`msgbench.run.eta.Eta`'s: every job's expected seconds from the
measured rates (those ``msgbench validate`` adds up), corrected by how long the finished
jobs took; ``>= 5m 10s`` where some job has no rate yet, ``?`` where no job's time is known.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from msgbench.run.eta import KINDS, Eta


def format_seconds(s: float) -> str:
    s = max(0, int(round(s)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m {s % 60:02d}s"
    return f"{s // 3600}h {s % 3600 // 60:02d}m"


def format_clock(s: float) -> str:
    """``h:mm:ss``, as the live display writes times."""
    s = max(0, int(round(s)))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class PlainProgress:
    """Progress of demos, streams and cells as plain, flushed lines.

    The interface is the runner's progress display's: ``start(kind, ident)`` (a job
    submitted), ``advance(kind, ident)`` and ``fail(kind, ident)`` (a job done, found
    cached, or failed), ``describe(running)`` (called on every loop of the driver), and use
    as a context manager (``with progress.bar:``), which prints a first and a last line.
    ``ident``: a demo set's key, a stream's id, a cell (or its key).

    Args:
        write: prints one line (e.g. ``print`` with flush).
        totals: jobs of each kind in this run; ``cells`` counts every cell of the plan.
        done_cells: cells already done before this run (counted in the cells' total).
        every: the longest gap between two lines (seconds).
        clock: seconds, monotonic (for tests).
        eta: the run's jobs and their expected seconds (default: jobs without rates).
    """

    def __init__(self, write: Callable[[str], None], totals: dict[str, int], done_cells: int = 0,
                 every: float = 60.0, clock: Callable[[], float] = time.monotonic, eta: Eta | None = None):
        self.write, self.every, self.clock = write, float(every), clock
        self.totals = {k: int(totals.get(k, 0)) for k in KINDS}
        self.done = {k: 0 for k in KINDS}
        self.done["cells"] = int(done_cells)
        self.skipped_cells = int(done_cells)
        self.failed = {k: 0 for k in KINDS}
        self.running: dict[str, int] = {}
        left = dict(self.totals, cells=self.totals["cells"] - self.skipped_cells)
        self.estimate = eta if eta is not None else Eta.of_counts(left, clock=clock)
        self.t0 = self.last = clock()
        self.bar = self  # the runner enters ``progress.bar``

    def __enter__(self) -> PlainProgress:
        self.t0 = self.last = self.clock()
        self.emit("started")
        return self

    def __exit__(self, *exc) -> None:
        self.running = {}
        self.emit("stopped" if exc[0] is not None else "finished")

    def _finished(self, kind: str) -> None:
        self.done[kind] += 1
        if self.running.get(kind):
            self.running[kind] -= 1  # until the driver's next describe

    def start(self, kind: str, ident: Any) -> None:
        self.estimate.start(kind, ident)

    def advance(self, kind: str, ident: Any = None) -> None:
        self.estimate.finish(kind, ident)
        self._finished(kind)
        self.emit(f"{kind} {self.done[kind]}/{self.totals[kind]}")

    def fail(self, kind: str, ident: Any = None) -> None:
        self.estimate.finish(kind, ident, failed=True)
        self._finished(kind)
        self.failed[kind] += 1
        self.emit(f"{kind} {self.done[kind]}/{self.totals[kind]} (1 failed)")

    def describe(self, running: dict[str, int]) -> None:
        self.running = dict(running)
        if self.clock() - self.last >= self.every:
            self.emit("running")

    def eta(self) -> str:
        """The time left as the line writes it: ``5m 10s``, ``>= 5m 10s`` or ``?``."""
        return self.estimate.remaining().text(format_seconds)

    def line(self, event: str) -> str:
        parts = []
        for k in KINDS:
            extra = [f"{self.running[k]} running"] if self.running.get(k) else []
            extra += [f"{self.failed[k]} failed"] if self.failed[k] else []
            parts.append(f"{k} {self.done[k]}/{self.totals[k]}" + (f" ({', '.join(extra)})" if extra else ""))
        failed = sum(self.failed.values())
        finished = all(self.done[k] >= self.totals[k] for k in KINDS)
        tail = "" if finished else f"; ETA {self.eta()}"
        return (f"[{self.clock() - self.t0:6.0f} s] {event}: {', '.join(parts)}, {failed} failed{tail}")

    def emit(self, event: str) -> None:
        self.write(self.line(event))
        self.last = self.clock()


class LiveProgress:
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
            extra = [f"{running.get(kind, 0)} running"]
            extra += [f"{self.failed[kind]} failed"] if self.failed[kind] else []
            self.bar.update(tid, description=f"{kind:8s} ({', '.join(extra)})", eta=left.text(format_clock, kind))
