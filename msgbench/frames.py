"""Frame names and frame rules, shared by the simulator side (tasks/) and the learning side
(data/, policy/, compose/), so neither imports the other for them.

A stream's frame is a task frame ("cube"), "EE" (the EE pose at the skill's start),
"world" (the identity: the global-frame baseline) or "acpl:<frame>" (ACPL's oriented
frame at that object). A frame rule says when held frame poses are read (docs/design.md,
"Frames and skills"): ``skill_start`` holds every frame at the skill's first step;
``every_chunk`` re-reads object frames at every chunk.
"""

from __future__ import annotations

import torch

import msgbench.geometry as g

EE_FRAME = "EE"  # the EE pose at the skill's start; read by the rollout, not by a FrameReader
WORLD_FRAME = "world"
ACPL_PREFIX = "acpl:"
FRAME_RULES = ("skill_start", "every_chunk")


def base_frames(name: str) -> list[str]:
    """The held frames a (possibly derived) frame is computed from."""
    if name == WORLD_FRAME:
        return []
    if name.startswith(ACPL_PREFIX):
        return [name[len(ACPL_PREFIX):], EE_FRAME]
    return [name]


def resolve_frame(name: str, held: dict[str, torch.Tensor]) -> torch.Tensor:
    """World pose (B, 7) of frame ``name`` from the held frame poses (name -> (B, 7)), wxyz, metres."""
    if name == WORLD_FRAME:
        ref = next(iter(held.values()))
        return g.identity_pose(ref.shape[0], dtype=ref.dtype, device=ref.device)
    if name.startswith(ACPL_PREFIX):
        obj = name[len(ACPL_PREFIX):]
        return g.acpl_frame(held[obj], held[EE_FRAME][..., :3])
    if name not in held:
        raise KeyError(f"frame {name!r} is not held; held frames: {sorted(held)}")
    return held[name]
