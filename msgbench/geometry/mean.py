"""Weighted means of poses with per-dimension weights (iterative tangent-space mean).

:func:`karcher_mean` is the one Karcher iteration in msgbench: :func:`weighted_pose_mean`
checks its inputs and calls it, and the composers call it with their fast quaternion
kernels (``quat=msgbench.compose.kernels``).
"""

from __future__ import annotations

from types import ModuleType

import torch

from msgbench.geometry import quaternion
from msgbench.geometry.pose import check_pose, make_pose


def to_pose_dims(weights: torch.Tensor, n_poses: int, batch_ndim: int) -> torch.Tensor:
    """Broadcast weights to per-dimension [x, y, z, rx, ry, rz].

    Args:
        weights: (..., N) scalar per sample, (..., N, 2) grouped [position, rotation],
            or (..., N, 6) per dimension. The number of leading dims tells them apart.
        n_poses: N.
        batch_ndim: number of leading batch dims of the poses (their ndim - 2).

    Returns:
        (..., N, 6).
    """
    if weights.ndim == batch_ndim + 1 and weights.shape[-1] == n_poses:
        return weights.unsqueeze(-1).expand(*weights.shape, 6)
    if weights.ndim == batch_ndim + 2 and weights.shape[-2] == n_poses and weights.shape[-1] in (2, 6):
        return weights.repeat_interleave(3, dim=-1) if weights.shape[-1] == 2 else weights
    raise ValueError(
        f"weights must have shape (..., N), (..., N, 2) or (..., N, 6) with N={n_poses} and "
        f"the poses' {batch_ndim} batch dims, got {tuple(weights.shape)}"
    )


def karcher_mean(q: torch.Tensor, w: torch.Tensor, *, iters: int = 20, tol: float = 1e-9,
                 quat: ModuleType = quaternion) -> torch.Tensor:
    """Per-axis weighted tangent (Karcher) mean of rotations, without input checks.

    The mean is refined in the body frame of the running estimate, each tangent axis with
    its own weights, starting from the sample of largest total weight. The shortest-arc
    Log takes every sample on the estimate's hemisphere, so q and -q agree.

    Args:
        q: (..., N, 4) wxyz unit.
        w: (..., N, 3) non-negative, summing to 1 over N per axis (broadcastable).
        iters: maximum fixed-point iterations.
        tol: stop when the largest update (radians) falls below this.
        quat: the quaternion operations (``quat_mul``, ``quat_exp``, ``quat_log``,
            ``quat_conj``, wxyz): ``geometry.quaternion`` or ``compose.kernels``.

    Returns:
        (..., 4) wxyz.
    """
    w = w.expand(*q.shape[:-1], 3)
    lead = w.sum(-1).argmax(dim=-1, keepdim=True)  # (..., 1)
    mean = torch.gather(q, -2, lead.unsqueeze(-1).expand(*lead.shape, 4)).squeeze(-2)
    for _ in range(iters):
        step = (w * quat.quat_log(quat.quat_mul(quat.quat_conj(mean).unsqueeze(-2), q))).sum(-2)
        mean = quat.quat_mul(mean, quat.quat_exp(step))
        if float(step.detach().abs().max()) < tol:
            break
    return mean


def weighted_pose_mean(
    poses: torch.Tensor,
    weights: torch.Tensor,
    *,
    iters: int = 20,
    tol: float = 1e-9,
) -> torch.Tensor:
    """Per-dimension weighted mean of poses on R^3 x S^3.

    Positions are averaged per axis; rotations take :func:`karcher_mean`.

    Args:
        poses: (..., N, 7) wxyz.
        weights: (..., N), (..., N, 2) or (..., N, 6); non-negative, and each
            dimension needs a positive total over N. They are normalised here.
        iters: maximum fixed-point iterations.
        tol: stop when the largest update (radians) falls below this.

    Returns:
        (..., 7).

    Raises:
        ValueError: bad shapes, negative weights, or a dimension whose weights sum to 0.
    """
    poses = check_pose(poses, "poses")
    if poses.ndim < 2:
        raise ValueError(f"poses must have shape (..., N, 7), got {tuple(poses.shape)}")
    w = to_pose_dims(weights.to(poses.dtype), poses.shape[-2], poses.ndim - 2)
    if bool((w < 0).any()):
        raise ValueError("weights must be non-negative")
    total = w.sum(dim=-2, keepdim=True)
    if bool((total <= 0).any()):
        raise ValueError("every dimension needs a positive total weight over the N poses")
    w = (w / total).expand(*poses.shape[:-1], 6)
    pos = (w[..., :3] * poses[..., :3]).sum(dim=-2)
    return make_pose(pos, karcher_mean(poses[..., 3:], w[..., 3:], iters=iters, tol=tol))
