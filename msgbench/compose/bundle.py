"""An MSGPolicy saved as one folder and loaded with one call: each stream's checkpoint plus
``policy.json`` (its ComposeConfig, seed, T_a) and the particle start poses."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from msgbench.atomic import atomic_folder
from msgbench.compose.config import ComposeConfig
from msgbench.compose.policy import MSGPolicy
from msgbench.policy.checkpoint import CheckpointError, load_stream, save_stream

BUNDLE_VERSION = 2  # 2: the weighting and its normalisation inside "compose" (ComposeConfig)
READS = (1, 2)


def save_policy(policy: MSGPolicy, path: Path) -> Path:
    """Write ``policy`` to the folder ``path`` (replaced atomically)."""
    from safetensors.torch import save_file

    path = Path(path)
    with atomic_folder(path) as tmp:
        files = []
        for k, streams in enumerate(policy.skills):
            files.append([save_stream(s, tmp / f"skill{k}-{i}.safetensors").name for i, s in enumerate(streams)])
        if policy.start_poses is not None:
            save_file({"start_poses": policy.start_poses.contiguous()}, str(tmp / "start_poses.safetensors"))
        meta = {"version": BUNDLE_VERSION, "streams": files, "seed": policy.seed,
                "exec_horizon": policy.exec_horizon, "compose": dataclasses.asdict(policy.cfg)}
        (tmp / "policy.json").write_text(json.dumps(meta, indent=2))
    return path


def load_policy(path: Path) -> MSGPolicy:
    """Load a folder written by :func:`save_policy`.

    Raises:
        CheckpointError: a missing or unreadable ``policy.json``, another bundle version, or a
            bad stream checkpoint (named).
    """
    from safetensors.torch import load_file

    path = Path(path)
    meta_file = path / "policy.json"
    try:
        meta = json.loads(meta_file.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{meta_file}: cannot be read as a policy bundle ({e})") from e
    if meta.get("version") not in READS:
        raise CheckpointError(f"{meta_file}: bundle version {meta.get('version')}, this msgbench reads "
                              f"{', '.join(map(str, READS))}")
    skills = [[load_stream(path / f) for f in files] for files in meta["streams"]]
    starts = None
    if (path / "start_poses.safetensors").exists():
        starts = load_file(str(path / "start_poses.safetensors"))["start_poses"]
    cfg = dict(meta["compose"])
    if meta["version"] == 1:  # the weighting was kept beside the compose options
        cfg.update(weighting=meta["weighting"], normalise_weights=meta["normalise_weights"])
    if cfg.get("data_scale") is not None:
        cfg["data_scale"] = tuple(cfg["data_scale"])
    return MSGPolicy(skills, ComposeConfig(**cfg), seed=meta["seed"], start_poses=starts,
                     exec_horizon=meta["exec_horizon"])


__all__ = ["load_policy", "save_policy"]
