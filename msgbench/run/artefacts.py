"""Artefacts as bytes: what a worker returns and what the driver writes.

No shared filesystem is assumed between the driver and its workers: a worker returns
its artefact (a demo folder, a checkpoint, a cell's traces) as bytes; the driver writes
it under its cache or results, atomically. Workers keep a node-local copy of the
inputs they were sent, under a content key, so a node unpacks each artefact once; a copy
is reused only while it holds exactly the bytes sent and they verify (its SHA-256s, see
:mod:`msgbench.checksum`), and is otherwise replaced by them.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from msgbench.atomic import atomic_folder, write_file
from msgbench.checksum import SUMS_NAME, ChecksumError, verify_blob, verify_files, verify_folder

Files = dict[str, bytes]  # relative path -> contents


def write_folder(files: Files, dest: Path) -> Path:
    """Write ``files`` as the folder ``dest``, atomically (a reader never sees half of it)."""
    with atomic_folder(dest) as tmp:
        for name, blob in files.items():
            target = tmp / name
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(blob)
    return Path(dest)


def node_cache() -> Path:
    """A worker's node-local cache root (``MSGBENCH_NODE_CACHE``, or a folder in the temp dir)."""
    default = Path(tempfile.gettempdir()) / f"msgbench-node-cache-{os.getuid()}"
    return Path(os.environ.get("MSGBENCH_NODE_CACHE", default))


def local_folder(files: Files, dest: Path) -> Path:
    """The node-local copy of a sealed folder artefact (one with ``SHA256SUMS``, as a demo
    set): the copy at ``dest`` if its SHA256SUMS is the one sent and every file matches it,
    else ``files`` written there afresh.

    Raises:
        ChecksumError: the files sent do not match their own SHA256SUMS.
    """
    dest = Path(dest)
    verify_files(files, dest, "the copy sent to this worker is damaged; rerun")
    sums = dest / SUMS_NAME
    if sums.is_file() and sums.read_bytes() == files[SUMS_NAME]:
        try:
            verify_folder(dest, "")
            return dest
        except (ChecksumError, OSError):
            pass  # a damaged or half-removed copy: replaced below
    return write_folder(files, dest)


def local_file(blob: bytes, dest: Path) -> Path:
    """The node-local copy of a self-sealed file (a stream checkpoint): the file at ``dest``
    if it verifies and carries the same SHA-256 as ``blob``, else ``blob`` written there.

    Raises:
        ChecksumError: ``blob`` does not match the SHA-256 it carries.
    """
    dest = Path(dest)
    digest = verify_blob(blob, dest, "the copy sent to this worker is damaged; rerun")
    if dest.is_file():
        try:
            if verify_blob(dest.read_bytes(), dest, "") == digest:
                return dest
        except (ChecksumError, OSError):
            pass
    return write_file(blob, dest)
