"""What one test run makes once for all its xdist workers.

The session's demo sets and test streams are recorded or trained in a folder that every
worker of the run shares, each under its own file lock (so one worker waits only for the
item it needs), and copied into the asking worker's cache: a worker's tests still write
only in their own cache, and a module never relies on another having run.
"""

from __future__ import annotations

import contextlib
import fcntl
import shutil
from pathlib import Path


@contextlib.contextmanager
def _locked(root: Path, name: str):
    locks = root / ".locks"
    locks.mkdir(parents=True, exist_ok=True)
    with open(locks / name, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)  # released when the file closes
        yield


class MadeOnce:
    """A root shared by the run's workers; ``demos`` and ``stream`` copy from it into a
    worker's cache, making the item there first if no worker has yet."""

    def __init__(self, root: Path):
        self.root = root

    def demos(self, spec, n: int, seed: int, into: Path):
        """The DemoSet of get_demos(spec, n, seed), loaded from the worker's cache ``into``."""
        from msgbench.tasks.recording import demo_dir, get_demos

        mine = demo_dir(spec, n, seed, into)
        if not mine.exists():
            shared = demo_dir(spec, n, seed, self.root)
            with _locked(self.root, f"demos-{spec.name}-{shared.name}"):
                get_demos(spec, n, seed, root=self.root)  # recorded by the first worker to ask
            shutil.copytree(shared, mine)
        return get_demos(spec, n, seed, root=into)

    def stream(self, demos, choice, cfg, train, into: Path) -> Path:
        """The checkpoint of get_stream(demos, choice, cfg, train) in the worker's cache ``into``."""
        from msgbench.policy.store import get_stream, stream_path

        mine = stream_path(demos, choice, cfg, train, root=into)
        if not mine.exists():
            shared = stream_path(demos, choice, cfg, train, root=self.root)
            with _locked(self.root, shared.name):
                if not shared.exists():
                    get_stream(demos, choice, cfg, train, root=self.root)
            mine.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(shared, mine)
        return mine
