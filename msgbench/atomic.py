"""Atomic writes of artefacts: fill a temporary name beside the target, then rename.

A reader never sees a half-written folder or file; a crash leaves only a hidden
``.name.tmp-*`` beside it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_folder(dest: Path) -> Iterator[Path]:
    """Yield a temporary folder; on success it replaces ``dest``, on error it is removed."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
        yield tmp
        if dest.exists():
            shutil.rmtree(dest)
        os.rename(tmp, dest)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def atomic_file(dest: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``dest`` for the caller to write; on success it replaces
    ``dest``, on error it is removed.

    The path keeps ``dest``'s suffix (writers such as ``np.savez`` add their own otherwise)
    and does not exist yet, so the writer creates it with the usual permissions.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.stem}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}{dest.suffix}")
    try:
        yield tmp
        os.replace(tmp, dest)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_file(blob: bytes, dest: Path) -> Path:
    """Write ``blob`` as the file ``dest``, atomically."""
    with atomic_file(dest) as tmp:
        tmp.write_bytes(blob)
    return Path(dest)
