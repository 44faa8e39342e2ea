"""A stream checkpoint read without its model: the checksum check and the msgbench metadata.

Readers that never build a stream (the status of a run, the report's weight figure)
use this module, so they import no torch model (:mod:`msgbench.policy.checkpoint`
writes and loads the model).
"""

from __future__ import annotations

import json
from pathlib import Path

from msgbench.checksum import ChecksumError, read_header, verify_blob

FORMAT_VERSION = 2  # 2: the file carries its SHA-256 (msgbench_sha256)


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, or does not match this version of msgbench."""


def fix_hint(path: Path) -> str:
    return f"delete {path} and rerun (msgbench run retrains it by itself)"


def verify_checkpoint(blob: bytes, path: Path | str) -> str:
    """Check a checkpoint's bytes against the SHA-256 they carry; returns the digest.

    Raises:
        CheckpointError: the bytes are damaged, truncated, or carry no digest.
    """
    try:
        return verify_blob(blob, path, fix_hint(Path(path)))
    except ChecksumError as e:
        raise CheckpointError(str(e)) from None


def read_verified(path: Path) -> bytes:
    """The checkpoint's bytes, checked against the SHA-256 they carry."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    blob = path.read_bytes()
    verify_checkpoint(blob, path)
    return blob


def read_metadata(path: Path, blob: bytes | None = None) -> dict:
    """The msgbench metadata of a checkpoint (its bytes verified), without loading weights."""
    path = Path(path)
    blob = read_verified(path) if blob is None else blob
    try:
        raw = (read_header(blob, str(path))[1].get("__metadata__") or {}).get("msgbench")
    except ChecksumError as e:
        raise CheckpointError(str(e)) from None
    if raw is None:
        raise CheckpointError(f"{path}: not a msgbench stream checkpoint (no msgbench metadata)")
    meta = json.loads(raw)
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {meta.get('format_version')}, this msgbench "
                              f"reads format {FORMAT_VERSION}; retrain the stream")
    return meta
