"""Stream checkpoints: one safetensors file holding weights and, in its metadata, everything
else DESIGN.md lists: config, normalisation, prior, frame name, skill, format version."""

from __future__ import annotations

import json
import os
from pathlib import Path


from msgbench.policy.priors import MixtureData
from msgbench.policy.stream import StreamConfig, StreamModel
from msgbench.policy.units import Normalizer
from msgbench.policy.variance import VarianceTable

FORMAT_VERSION = 1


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
    save_file(tensors, str(tmp), metadata={"msgbench": json.dumps(meta)})
    os.replace(tmp, path)
    return path


def read_metadata(path: Path) -> dict:
    """The msgbench metadata of a checkpoint, without loading weights."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = (f.metadata() or {}).get("msgbench")
    except Exception as e:  # safetensors raises its own error types for bad headers
        raise CheckpointError(f"{path}: not a readable safetensors file ({e})") from e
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
        CheckpointError: missing or corrupt file, another format version, or weights that do
            not fit the stored config.
    """
    from safetensors.torch import load_file

    meta = read_metadata(path)
    try:
        tensors = load_file(str(path))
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
