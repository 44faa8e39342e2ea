"""The weighted per-dimension mean of F flow states: how the ensemble (and flow composition
without sample matching) turns F world samples into one (docs/design.md, "Composers")."""

from __future__ import annotations

from types import ModuleType

import torch

from msgbench.geometry import quaternion
from msgbench.geometry.mean import karcher_mean


def weighted_state_mean(states: torch.Tensor, w: torch.Tensor, *, quat: ModuleType = quaternion) -> torch.Tensor:
    """Per-dimension weighted mean over streams.

    Args:
        states: (..., F, 8) world states [pos, quat wxyz, gripper].
        w: (..., F, 7) over [x, y, z, rx, ry, rz, gripper], non-negative, broadcastable;
            normalised here per dimension.
        quat: the quaternion operations of the caller's backend.

    Returns:
        (..., 8): positions and gripper averaged, rotations by the hemisphere-aligned
        Karcher mean (``geometry.mean.karcher_mean``).

    Raises:
        ValueError: a negative weight, or a dimension whose weights sum to 0.
    """
    w = w.to(states.device, states.dtype).expand(*states.shape[:-1], 7)
    total = w.sum(-2, keepdim=True)
    if bool((w < 0).any()) or bool((total[..., :6] <= 0).any()):
        raise ValueError("weights must be non-negative, with a positive total over the streams per pose dimension")
    w = w / total.clamp_min(1e-12)
    lin = (w[..., [0, 1, 2, 6]] * states[..., [0, 1, 2, 7]]).sum(-2)
    q = karcher_mean(states[..., 3:7], w[..., 3:6], quat=quat)
    return torch.cat([lin[..., :3], q, lin[..., 3:]], dim=-1)
