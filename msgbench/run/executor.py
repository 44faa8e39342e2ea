"""Where a run's jobs execute: Ray workers, or this process.

The driver (``run.runner``) sees only this interface: ``remote(fn, fresh)`` makes a
submitter, ``put`` shares a value with later jobs, ``wait`` returns the finished handles,
``get`` a job's result (raising its error), ``slots`` how many jobs run at once,
``cancel`` and ``shutdown``.
:class:`RayExecutor` is what ``msgbench run`` uses; :class:`InlineExecutor` runs the jobs
in this process, one at a time in submission order, so the driver's rules (retries,
dependency failures, damaged caches, resume) are tested on plain functions without a
cluster.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from typing import Any

SLOTS_EVERY = 10.0  # seconds between asks of a cluster's CPUs


class RayExecutor:
    """Jobs as Ray tasks: a local Ray of ``workers`` CPUs, or the cluster at ``address``.

    Ray retries nothing itself: the driver does, and logs each retry. ``fresh`` jobs (the
    simulator's) get a new worker process each, so no simulator state leaks between them.
    """

    def __init__(self, workers: int, address: str | None = None):
        import ray

        self.ray = ray
        self.workers, self.address = workers, address
        self._slots, self._asked = workers, -math.inf
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        if address:
            ray.init(address=address, log_to_driver=False)
        else:  # "local": never join a cluster that happens to run on this machine
            ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False)

    def slots(self) -> int:
        """Jobs that can run at once (each takes one CPU): the local workers, or the
        cluster's CPUs, asked again at most every ``SLOTS_EVERY`` seconds (nodes come and go)."""
        if self.address and time.monotonic() - self._asked >= SLOTS_EVERY:
            self._asked = time.monotonic()
            self._slots = max(1, int(self.ray.cluster_resources().get("CPU", 1)))
        return self._slots

    def remote(self, fn: Callable, fresh: bool = False) -> Callable[..., Any]:
        opts = dict(num_cpus=1, max_retries=0, retry_exceptions=False)
        task = self.ray.remote(max_calls=1, **opts)(fn) if fresh else self.ray.remote(**opts)(fn)
        return task.remote

    def put(self, value: Any) -> Any:
        return self.ray.put(value)

    def wait(self, handles: list, timeout: float) -> list:
        ready, _ = self.ray.wait(handles, num_returns=1, timeout=timeout)
        return ready

    def get(self, handle: Any) -> Any:
        return self.ray.get(handle)

    def cancel(self, handle: Any) -> None:
        self.ray.cancel(handle, force=True)

    def shutdown(self) -> None:
        self.ray.shutdown()


class _Job:
    """An inline job: run when the driver first waits on it, then its value or its error."""

    def __init__(self, fn: Callable, args: tuple):
        self.fn, self.args, self.ran = fn, args, False
        self.value, self.error = None, None

    def run(self) -> None:
        if not self.ran:
            self.ran = True
            try:
                self.value = self.fn(*self.args)
            except Exception as e:  # raised again by ``get``, as Ray does
                self.error = e


class InlineExecutor:
    """Every job runs in this process, one at a time, oldest first, when the driver waits
    (no cluster, no pickling)."""

    def slots(self) -> int:
        return 1

    def remote(self, fn: Callable, fresh: bool = False) -> Callable[..., _Job]:
        return lambda *args: _Job(fn, args)

    def put(self, value: Any) -> Any:
        return value

    def wait(self, handles: list, timeout: float) -> list:
        handles[0].run()
        return handles[:1]

    def get(self, handle: _Job) -> Any:
        handle.run()
        if handle.error is not None:
            raise handle.error
        return handle.value

    def cancel(self, handle: Any) -> None:
        pass

    def shutdown(self) -> None:
        pass
