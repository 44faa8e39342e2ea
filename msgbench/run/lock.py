"""One writer per results folder.

``msgbench run`` holds an exclusive ``flock`` on ``results/<suite>/.lock`` from before
its first step to its end, and writes its pid, host, start time and command into the
file. A second run into the same folder finds the lock taken and stops at once, naming
the holder. The kernel drops a ``flock`` when the last process holding it ends, however
it ends (``kill -9`` included), so a lock left by a dead run never blocks the next one:
the file stays, the lock does not. The file is never removed (removing it while another
run opens it would give the two runs two different locks).

Readers (``msgbench status``, ``report``) take no lock; :func:`holder` tells them who is
writing, if anyone.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

LOCK_NAME = ".lock"
TRIES = 5  # a reader's probe holds a shared lock for microseconds: a few tries step past it
TRY_GAP_S = 0.05
RECORD_WAIT_S = 1.0  # how long to wait for a holder that has just taken the lock to write its record


def _read_record(path: Path) -> dict[str, Any]:
    """The holder's record ({} if none can be read)."""
    try:
        record = json.loads(path.read_text(encoding="utf-8") or "{}")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return record if isinstance(record, dict) else {}


def describe(record: dict[str, Any]) -> str:
    """``pid 123 on host, started 2024-05-01 12:00:00 (msgbench run ...)``, from what is known."""
    if not record.get("pid"):
        return "a run whose record could not be read"
    text = f"pid {record['pid']} on {record.get('host', '?')}"
    if isinstance(record.get("started"), (int, float)):
        text += ", started " + time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(record["started"]))
    if record.get("command"):
        text += f" ({record['command']})"
    return text


class LockHeld(RuntimeError):
    """The results folder is held by another run; ``holder`` is its record."""

    def __init__(self, folder: Path, holder: dict[str, Any]):
        self.folder, self.holder = Path(folder), holder
        pid, host = holder.get("pid"), holder.get("host")
        where = f" on {host}" if host and host != socket.gethostname() else ""
        stop = f"stop it (kill -INT {pid}{where})" if pid else "stop it"
        super().__init__(f"{folder}: another run is writing these results: {describe(holder)}. Two runs into one "
                         f"results folder would record, train and log the same work twice; wait for it to end, "
                         f"or {stop}, then run again")


class RunLock:
    """The exclusive lock of one results folder: ``acquire`` (or ``with``) and ``release``."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self._fd: int | None = None

    def acquire(self, **info: Any) -> RunLock:
        """Take the lock at once or raise :class:`LockHeld`; ``info`` joins the holder's record
        (pid, host, start time)."""
        if self._fd is not None:
            raise RuntimeError(f"{self.path}: already held by this lock")
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            for attempt in range(TRIES):
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if attempt == TRIES - 1:
                        raise LockHeld(self.folder, self._holder_record()) from None
                    time.sleep(TRY_GAP_S)
            record = dict(pid=os.getpid(), host=socket.gethostname(), started=time.time(), **info)
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        except BaseException:
            os.close(fd)  # closing drops the lock if it was taken
            raise
        self._fd = fd
        return self

    def _holder_record(self) -> dict[str, Any]:
        """The record of the run that holds the lock, waiting briefly for one that has just taken it."""
        deadline = time.monotonic() + RECORD_WAIT_S
        while True:
            record = _read_record(self.path)
            if record.get("pid") or time.monotonic() > deadline:
                return record
            time.sleep(TRY_GAP_S)

    def release(self) -> None:
        """Empty the record (while still holding the lock) and let go; a no-op if not held."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.ftruncate(fd, 0)
        finally:
            os.close(fd)  # drops the flock

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> RunLock:
        return self if self.held else self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def holder(folder: Path) -> dict[str, Any] | None:
    """The record of the run writing into ``folder`` now, or None if none is. A probe that
    never waits and takes nothing a run needs for longer than a moment."""
    path = Path(folder) / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:  # no lock file (never run), or not ours to read
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read_record(path)
        except OSError:
            return None
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)
