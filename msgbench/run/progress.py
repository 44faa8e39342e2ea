"""Plain progress lines for a run whose output is not a terminal (a log file, a pipe).

A live display writes nothing useful to a file, so a run that is not in a terminal
prints one line at every finished job (a demo set, a stream or a cell, done or failed)
and at least once a ``every`` seconds in between::

    [  312 s] cells 3/6 (1 failed): demos 1/1, streams 4/4, cells 3/6 (2 running), 1 failed; ETA 5m 10s

The ETA extrapolates the share of this run's jobs finished so far (demos, streams and
cells counted alike) over the time spent; it is ``?`` until a job has finished.
"""

from __future__ import annotations

import time
from collections.abc import Callable

KINDS = ("demos", "streams", "cells")


def format_seconds(s: float) -> str:
    s = max(0, int(round(s)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m {s % 60:02d}s"
    return f"{s // 3600}h {s % 3600 // 60:02d}m"


class PlainProgress:
    """Progress of demos, streams and cells as plain, flushed lines.

    The interface is the runner's progress display's: ``advance(kind)``, ``fail(kind)``,
    ``describe(running)`` (called on every loop of the driver), and use as a context
    manager (``with progress.bar:``), which prints a first and a last line.

    Args:
        write: prints one line (e.g. ``print`` with flush).
        totals: jobs of each kind in this run; ``cells`` counts every cell of the plan.
        done_cells: cells already done before this run (counted in the cells' total).
        every: the longest gap between two lines (seconds).
        clock: seconds, monotonic (for tests).
    """

    def __init__(self, write: Callable[[str], None], totals: dict[str, int], done_cells: int = 0,
                 every: float = 60.0, clock: Callable[[], float] = time.monotonic):
        self.write, self.every, self.clock = write, float(every), clock
        self.totals = {k: int(totals.get(k, 0)) for k in KINDS}
        self.done = {k: 0 for k in KINDS}
        self.done["cells"] = int(done_cells)
        self.skipped_cells = int(done_cells)
        self.failed = {k: 0 for k in KINDS}
        self.running: dict[str, int] = {}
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

    def advance(self, kind: str) -> None:
        self._finished(kind)
        self.emit(f"{kind} {self.done[kind]}/{self.totals[kind]}")

    def fail(self, kind: str) -> None:
        self._finished(kind)
        self.failed[kind] += 1
        self.emit(f"{kind} {self.done[kind]}/{self.totals[kind]} (1 failed)")

    def describe(self, running: dict[str, int]) -> None:
        self.running = dict(running)
        if self.clock() - self.last >= self.every:
            self.emit("running")

    def eta(self) -> float | None:
        """Seconds left, or None before the first finished job."""
        total = sum(self.totals.values()) - self.skipped_cells
        done = sum(self.done.values()) - self.skipped_cells
        if done <= 0 or total <= 0:
            return None
        return (self.clock() - self.t0) * (total - done) / done

    def line(self, event: str) -> str:
        parts = []
        for k in KINDS:
            extra = [f"{self.running[k]} running"] if self.running.get(k) else []
            extra += [f"{self.failed[k]} failed"] if self.failed[k] else []
            parts.append(f"{k} {self.done[k]}/{self.totals[k]}" + (f" ({', '.join(extra)})" if extra else ""))
        failed = sum(self.failed.values())
        eta = self.eta()
        finished = all(self.done[k] >= self.totals[k] for k in KINDS)
        tail = "" if finished else f"; ETA {format_seconds(eta) if eta is not None else '?'}"
        return (f"[{self.clock() - self.t0:6.0f} s] {event}: {', '.join(parts)}, {failed} failed{tail}")

    def emit(self, event: str) -> None:
        self.write(self.line(event))
        self.last = self.clock()
