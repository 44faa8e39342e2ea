"""Stream checkpoints: one safetensors file holding weights and, in its metadata, everything
else DESIGN.md lists: config, normalisation, prior, frame name, skill, format version, and
the file's own SHA-256 (:mod:`msgbench.checksum`), verified by every read."""

from __future__ import annotations

import json
import os
from pathlib import Path


from msgbench.checksum import ChecksumError, placeholder, seal_blob, verify_blob
from msgbench.policy.priors import MixtureData
from msgbench.policy.stream import StreamConfig, StreamModel
from msgbench.policy.units import Normalizer
from msgbench.policy.variance import VarianceTable

FORMAT_VERSION = 2  # 2: the file carries its SHA-256 (msgbench_sha256)


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, or does not match this version of msgbench."""


def save_stream(model: StreamModel, path: Path, extra: dict | None = None) -> Path:
    """Write ``model`` to ``path`` (a .safetensors file), atomically (temporary name, then rename)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v.detach().contiguous() for k, v in model.state_dict().items()}
    tensors["variance.logvar"] = model.variance.logvar.contiguous()
    if model.mixture is not None:
        tensors["mixture.frames"] = model.mixture.frames.contiguous()
        tensors["mixture.center"] = model.mixture.center.contiguous()
    meta = dict(
        format_version=FORMAT_VERSION, task=model.task, skill=model.skill, frame=model.frame,
        config=model.cfg.to_dict(), prior=model.cfg.prior.kind,
        normalization=dict(shift=list(model.norm.shift), alpha=model.norm.alpha),
        mixture_pos_std=None if model.mixture is None else model.mixture.pos_std,
        extra=extra or {},
    )
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    save_file(tensors, str(tmp), metadata={"msgbench": json.dumps(meta), **placeholder()})
    tmp.write_bytes(seal_blob(tmp.read_bytes()))
    os.replace(tmp, path)
    return path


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


def _read_verified(path: Path) -> bytes:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    blob = path.read_bytes()
    verify_checkpoint(blob, path)
    return blob


def read_metadata(path: Path, blob: bytes | None = None) -> dict:
    """The msgbench metadata of a checkpoint (its bytes verified), without loading weights."""
    from msgbench.checksum import read_header

    path = Path(path)
    blob = _read_verified(path) if blob is None else blob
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


def load_stream(path: Path) -> StreamModel:
    """Load a stream saved by :func:`save_stream`, in eval mode.

    Raises:
        CheckpointError: missing or damaged file (its SHA-256 differs), another format
            version, or weights that do not fit the stored config.
    """
    from safetensors.torch import load

    blob = _read_verified(path)  # read once: the bytes checked are the bytes loaded
    meta = read_metadata(path, blob)
    try:
        tensors = load(blob)
    except Exception as e:
        raise CheckpointError(f"{path}: weights cannot be read ({e})") from e
    cfg = StreamConfig.from_dict(meta["config"])
    mixture = None
    if "mixture.frames" in tensors:
        mixture = MixtureData(frames=tensors["mixture.frames"], center=tensors["mixture.center"],
                              pos_std=meta["mixture_pos_std"])
    norm = Normalizer(tuple(meta["normalization"]["shift"]), meta["normalization"]["alpha"])
    model = StreamModel(cfg, frame=meta["frame"], skill=meta["skill"], task=meta["task"], norm=norm,
                        variance=VarianceTable(tensors["variance.logvar"]), mixture=mixture)
    state = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not match the stored config ({e})") from e
    return model.eval()
