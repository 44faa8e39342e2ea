"""Stream checkpoints: one safetensors file holding weights and, in its metadata, everything
else docs/design.md lists: config, normalisation, prior, frame name, skill, format version, and
the file's own SHA-256 (:mod:`msgbench.checksum`), verified by every read. Reading the
metadata alone, without the model: :mod:`msgbench.policy.checkpoint_header`."""

from __future__ import annotations

import json
from pathlib import Path

from safetensors.torch import load, save_file

from msgbench.atomic import atomic_file
from msgbench.checksum import placeholder, seal_blob
from msgbench.policy.checkpoint_header import FORMAT_VERSION, CheckpointError, read_metadata, read_verified
from msgbench.policy.priors import MixtureData
from msgbench.policy.stream import StreamConfig, StreamModel
from msgbench.policy.units import Normalizer
from msgbench.policy.variance import VarianceTable


def save_stream(model: StreamModel, path: Path, extra: dict | None = None) -> Path:
    """Write ``model`` to ``path`` (a .safetensors file), atomically (temporary name, then rename)."""
    path = Path(path)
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
    with atomic_file(path) as tmp:
        save_file(tensors, str(tmp), metadata={"msgbench": json.dumps(meta), **placeholder()})
        tmp.write_bytes(seal_blob(tmp.read_bytes()))
    return path


def load_stream(path: Path) -> StreamModel:
    """Load a stream saved by :func:`save_stream`, in eval mode.

    Raises:
        CheckpointError: missing or damaged file (its SHA-256 differs), another format
            version, or weights that do not fit the stored config.
    """
    blob = read_verified(path)  # read once: the bytes checked are the bytes loaded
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
