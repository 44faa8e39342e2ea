"""What produced a result: the code (git commit, dirty tree, msgbench and stage versions),
the packages and the machine. Recorded in ``suite.json`` and every cell's ``metrics.json``.

Cheap and import-free: package versions come from their installed metadata (nothing is
imported), the commit from ``git`` in msgbench's own checkout (None when msgbench is
installed without one), the GPU from torch only if torch is already imported.
"""

from __future__ import annotations

import functools
import importlib.metadata
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

from msgbench import versions

PACKAGES = ("torch", "mani-skill", "sapien", "numpy")
SOURCE = Path(__file__).resolve().parents[1]  # the checkout msgbench is imported from


def _git(*args: str) -> str | None:
    try:
        proc = subprocess.run(["git", "-C", str(SOURCE), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return proc.stdout if proc.returncode == 0 else None


def git_state() -> dict[str, Any]:
    """``{"commit": full hash or None, "dirty": bool or None}``. Dirty: any tracked file
    changed, or any file git does not ignore left untracked, under msgbench's checkout."""
    commit = _git("rev-parse", "HEAD")
    if commit is None:
        return dict(commit=None, dirty=None)
    status = _git("status", "--porcelain")
    return dict(commit=commit.strip(), dirty=None if status is None else bool(status.strip()))


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def packages() -> dict[str, str | None]:
    return {name: _version(name) for name in ("msgbench", *PACKAGES)}


@functools.cache
def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _gpu() -> str | None:
    torch = sys.modules.get("torch")
    try:
        if torch is not None and torch.cuda.is_available():
            return torch.cuda.get_device_name(0)
    except Exception:  # a broken driver must not cost the result
        return None
    return None


def machine() -> dict[str, Any]:
    """CPU model, logical cores (and those this process may use), GPU if torch sees one."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return dict(cpu=_cpu_model(), cores=os.cpu_count(), usable_cores=usable, gpu=_gpu(),
                platform=platform.platform(), python=platform.python_version())


def provenance() -> dict[str, Any]:
    """Everything above, for one record (the git state is read afresh each time)."""
    return dict(git=git_state(), packages=packages(), code_versions=versions.all_versions(), machine=machine())


def short(commit: str | None, dirty: bool | None) -> str:
    """``abc1234`` / ``abc1234+dirty`` / ``unknown``, for reports."""
    if not commit:
        return "unknown"
    return commit[:7] + ("+dirty" if dirty else "")
