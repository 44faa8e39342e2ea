"""The policy interface the rollout loop drives (DESIGN.md, "Interfaces")."""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import torch


@dataclasses.dataclass
class Chunk:
    """A predicted action chunk for B envs. World frame, wxyz, metres.

    Attributes:
        poses: (B, T_p, 7) EE target poses.
        gripper: (B, T_p) gripper commands, 1 open, -1 closed.
        progress: (B, T_p) composed skill progress of each element.
        diagnostics: per-call extras for traces (weights (B, F, groups), particles
            (B, F, K, T_p, 7), per-stream samples (B, F, T_p, 7), ...).
    """

    poses: torch.Tensor
    gripper: torch.Tensor
    progress: torch.Tensor
    diagnostics: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.poses.ndim != 3 or self.poses.shape[-1] != 7:
            raise ValueError(f"Chunk.poses must be (B, T_p, 7), got {tuple(self.poses.shape)}")
        if self.gripper.shape != self.poses.shape[:2] or self.progress.shape != self.poses.shape[:2]:
            raise ValueError(
                f"Chunk.gripper and Chunk.progress must be (B, T_p) = {tuple(self.poses.shape[:2])}, "
                f"got {tuple(self.gripper.shape)} and {tuple(self.progress.shape)}"
            )


class Policy(Protocol):
    """What the rollout loop calls. ``skill`` is the index of the current skill."""

    def reset(self) -> None: ...

    def predict(self, ee_pose: torch.Tensor, frames: dict[str, torch.Tensor], gripper: torch.Tensor,
                *, skill: int) -> Chunk:
        """ee_pose: (B, 7) world; frames: name -> (B, 7) world, the skill's frames as read by
        the rollout; gripper: (B,) last commanded gripper. Returns a Chunk of T_p >= T_a."""
        ...
