"""SHA-256 checksums of artefacts, written with them and verified on every read.

Two forms, both plain SHA-256 of the bytes on disk:

- A folder artefact (a demo set, a cell's results with its traces) holds ``SHA256SUMS``
  at its root: one ``<hex>  <relative path>`` line per other file, the format of
  ``sha256sum``, so ``cd FOLDER && sha256sum -c SHA256SUMS`` checks it by hand too.
- A single-file artefact (a stream checkpoint, safetensors) carries its own digest in its
  header metadata (``msgbench_sha256``): the SHA-256 of the whole file with that value
  written as 64 zeros. The bytes then verify themselves wherever they travel (the Ray
  object store, a node-local copy), with no sidecar to lose.

Pure hashlib: no torch, no simulator.
"""

from __future__ import annotations

import functools
import hashlib
import json
import time
from collections.abc import Mapping
from pathlib import Path

SUMS_NAME = "SHA256SUMS"
SEAL_KEY = "msgbench_sha256"
_ZERO = "0" * 64


_SPENT = [0.0, 0]  # seconds spent in this module's public functions by this process, and nesting depth


def spent() -> float:
    """Seconds this process has spent computing and checking checksums (reading the bytes
    of files it checks included), for measuring their cost."""
    return _SPENT[0]


def _timed(fn):
    @functools.wraps(fn)
    def inner(*args, **kwargs):
        if _SPENT[1]:
            return fn(*args, **kwargs)
        _SPENT[1] = 1
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            _SPENT[0] += time.perf_counter() - t0
            _SPENT[1] = 0
    return inner


class ChecksumError(RuntimeError):
    """An artefact whose bytes differ from its checksum, or that has none; the message
    names the file and what to do."""


def sha256(blob: bytes) -> str:
    return hashlib.sha256(blob).hexdigest()


@_timed
def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ------------------------------------------------------------------ folders
@_timed
def sums_text(files: Mapping[str, bytes]) -> bytes:
    """The ``SHA256SUMS`` of ``files`` (relative path -> bytes), in sha256sum's format."""
    lines = [f"{sha256(blob)}  {name}\n" for name, blob in sorted(files.items()) if name != SUMS_NAME]
    return "".join(lines).encode()


def parse_sums(text: bytes, where: str) -> dict[str, str]:
    out = {}
    for i, line in enumerate(text.decode("utf-8", errors="replace").splitlines(), 1):
        digest, sep, name = line.partition("  ")
        if not sep or len(digest) != 64 or not name:
            raise ChecksumError(f"{where}:{i}: not a SHA256SUMS line ({line[:80]!r})")
        out[name] = digest
    return out


@_timed
def seal(files: Mapping[str, bytes]) -> dict[str, bytes]:
    """``files`` plus their ``SHA256SUMS``."""
    out = {k: v for k, v in files.items() if k != SUMS_NAME}
    out[SUMS_NAME] = sums_text(out)
    return out


@_timed
def verify_files(files: Mapping[str, bytes], where: Path | str, fix: str) -> None:
    """Check a folder's files held in memory (as :func:`read_folder`
    gives them) against the ``SHA256SUMS`` among them. ``where`` names the folder in
    messages; ``fix`` says what to do.

    Raises:
        ChecksumError: no SHA256SUMS, a listed file missing, a file not listed, or a digest
            that differs.
    """
    where = Path(where)
    if SUMS_NAME not in files:
        raise ChecksumError(f"{where / SUMS_NAME}: missing, so {where} cannot be verified; {fix}")
    listed = parse_sums(files[SUMS_NAME], str(where / SUMS_NAME))
    for name, digest in listed.items():
        if name not in files:
            raise ChecksumError(f"{where / name}: missing (listed in {SUMS_NAME}); {fix}")
        if sha256(files[name]) != digest:
            raise ChecksumError(f"{where / name}: damaged (its SHA-256 differs from {where / SUMS_NAME}); {fix}")
    extra = sorted(set(files) - set(listed) - {SUMS_NAME})
    if extra:
        raise ChecksumError(f"{where / extra[0]}: not listed in {where / SUMS_NAME}; {fix}")


def read_folder(path: Path) -> dict[str, bytes]:
    """Every file under ``path`` (at any depth), by its relative path, in sorted order: a
    folder artefact as it is sealed, verified and sent."""
    path = Path(path)
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


@_timed
def verify_folder(path: Path, fix: str) -> None:
    """Check every file of the folder ``path`` against its ``SHA256SUMS``."""
    verify_files(read_folder(path), Path(path), fix)


def sealing_folder(path: Path, levels: int = 4) -> Path | None:
    """The nearest folder at or above ``path``'s parent that holds a SHA256SUMS (None if none)."""
    p = Path(path).resolve().parent
    for _ in range(levels):
        if (p / SUMS_NAME).is_file():
            return p
        if p.parent == p:
            break
        p = p.parent
    return None


@_timed
def verify_member(path: Path, fix: str) -> bool:
    """Check one file against the SHA256SUMS of the folder artefact it belongs to. Returns
    False if no enclosing folder has one (a file written outside any artefact)."""
    path = Path(path)
    root = sealing_folder(path)
    if root is None:
        return False
    listed = parse_sums((root / SUMS_NAME).read_bytes(), str(root / SUMS_NAME))
    name = str(path.resolve().relative_to(root))
    if name not in listed:
        raise ChecksumError(f"{path}: not listed in {root / SUMS_NAME}; {fix}")
    if sha256_file(path) != listed[name]:
        raise ChecksumError(f"{path}: damaged (its SHA-256 differs from {root / SUMS_NAME}); {fix}")
    return True


# ----------------------------------------------------- self-sealed safetensors
def read_header(blob: bytes, where: str) -> tuple[int, dict]:
    if len(blob) < 8:
        raise ChecksumError(f"{where}: truncated ({len(blob)} bytes)")
    n = int.from_bytes(blob[:8], "little")
    if n > len(blob) - 8:
        raise ChecksumError(f"{where}: truncated (header of {n} bytes, file of {len(blob)})")
    try:
        return n, json.loads(blob[8:8 + n])
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ChecksumError(f"{where}: damaged header ({e})") from None


def _with_digest(blob: bytes, n: int, old: str, new: str) -> bytes:
    pattern = f'"{SEAL_KEY}":"{old}"'.encode()
    header = blob[8:8 + n]
    if header.count(pattern) != 1:
        raise ChecksumError(f"the {SEAL_KEY} entry is not where it belongs in the header")
    return blob[:8] + header.replace(pattern, f'"{SEAL_KEY}":"{new}"'.encode()) + blob[8 + n:]


def placeholder() -> dict[str, str]:
    """The metadata entry to pass to safetensors' ``save_file`` before :func:`seal_blob`."""
    return {SEAL_KEY: _ZERO}


@_timed
def seal_blob(blob: bytes) -> bytes:
    """A safetensors file written with :func:`placeholder` metadata, with its digest filled in."""
    n, _ = read_header(blob, "checkpoint")
    return _with_digest(blob, n, _ZERO, sha256(blob))


@_timed
def verify_blob(blob: bytes, where: Path | str, fix: str) -> str:
    """Check a self-sealed safetensors file's bytes; returns its digest.

    Raises:
        ChecksumError: truncated, a damaged header, no digest, or a digest that differs.
    """
    n, header = read_header(blob, str(where))
    digest = (header.get("__metadata__") or {}).get(SEAL_KEY)
    if not isinstance(digest, str) or len(digest) != 64:
        raise ChecksumError(f"{where}: carries no {SEAL_KEY} (written by an older msgbench or another "
                            f"tool), so it cannot be verified; {fix}")
    try:
        zeroed = _with_digest(blob, n, digest, _ZERO)
    except ChecksumError as e:
        raise ChecksumError(f"{where}: damaged header ({e}); {fix}") from None
    if sha256(zeroed) != digest:
        raise ChecksumError(f"{where}: damaged (its SHA-256 differs from the one it was written with); {fix}")
    return digest
