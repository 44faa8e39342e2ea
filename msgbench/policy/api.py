"""The policy interface the rollout loop drives (DESIGN.md, "Interfaces")."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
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
    """What the rollout loop calls.

    ``reset(seeds)`` starts one episode per seed (the env reset seeds, in batch order);
    every random draw of episode b then comes from its own generator, seeded from (the
    policy's seed, seeds[b]), so an episode's result does not depend on its batch.
    ``reset()`` without seeds keeps one generator for the whole batch.
    """

    def reset(self, seeds: Sequence[int] | None = None) -> None: ...

    def predict(self, ee_pose: torch.Tensor, frames: dict[str, torch.Tensor], gripper: torch.Tensor,
                *, skill: torch.Tensor, envs: torch.Tensor | None = None) -> Chunk:
        """ee_pose: (b, 7) world; frames: name -> (b, 7) world, the skills' frames as read by
        the rollout; gripper: (b,) last commanded gripper; skill: (b,) skill index per env;
        envs: (b,) which episodes of the last reset these rows are (default: all, in order;
        the rollout passes the envs still running). Returns a Chunk of T_p >= T_a."""
        ...


def episode_rows(envs: torch.Tensor | None, b: int) -> torch.Tensor:
    """(b,) episode index of each input row: ``envs``, or 0..b-1 when every episode is there."""
    if envs is None:
        return torch.arange(b)
    envs = torch.as_tensor(envs, dtype=torch.long).reshape(-1)
    if len(envs) != b:
        raise ValueError(f"envs names {len(envs)} episodes for {b} input rows")
    return envs
