"""Rigid poses ``[x, y, z, qw, qx, qy, qz]`` (metres, wxyz), batched torch.

A pose T = (p, q) maps local points to its parent: ``x_parent = p + R(q) x_local``.
The paper's frame transform of an EE pose into frame f is ``T_f^-1 * T_ee``.
"""

from __future__ import annotations

import torch

from msgbench.geometry.quaternion import (
    check_quat,
    quat_conj,
    quat_exp,
    quat_log,
    quat_mul,
    quat_rotate,
    quat_slerp,
)


def check_pose(pose: torch.Tensor, name: str = "pose") -> torch.Tensor:
    """Validate a pose tensor and normalise its quaternion.

    Args:
        pose: (..., 7) [x, y, z, qw, qx, qy, qz].
        name: argument name used in error messages.

    Returns:
        (..., 7) with a unit quaternion.

    Raises:
        TypeError, ValueError: wrong type, wrong last dim, or zero quaternion.
    """
    if not isinstance(pose, torch.Tensor) or not pose.is_floating_point():
        raise TypeError(f"{name} must be a floating torch tensor, got {type(pose).__name__}")
    if pose.ndim == 0 or pose.shape[-1] != 7:
        raise ValueError(
            f"{name} must have shape (..., 7) = [x, y, z, qw, qx, qy, qz], got {tuple(pose.shape)}"
        )
    return torch.cat([pose[..., :3], check_quat(pose[..., 3:], name=f"{name} quaternion")], dim=-1)


def make_pose(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Join positions (..., 3) and wxyz quaternions (..., 4), broadcastable, into (..., 7)."""
    shape = torch.broadcast_shapes(p.shape[:-1], q.shape[:-1])
    return torch.cat([p.expand(*shape, 3), q.expand(*shape, 4)], dim=-1)


def identity_pose(*batch: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """(*batch, 7) identity poses."""
    out = torch.zeros(*batch, 7, dtype=dtype, device=device)
    out[..., 3] = 1.0
    return out


def compose(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a * b: apply b, then a. a, b: (..., 7), broadcastable. Returns (..., 7)."""
    a, b = check_pose(a, "a"), check_pose(b, "b")
    p = a[..., :3] + quat_rotate(a[..., 3:], b[..., :3])
    return make_pose(p, quat_mul(a[..., 3:], b[..., 3:]))


def inverse(a: torch.Tensor) -> torch.Tensor:
    """a^-1, so that compose(a, inverse(a)) is the identity. a: (..., 7). Returns (..., 7)."""
    a = check_pose(a, "a")
    q_inv = quat_conj(a[..., 3:])
    return make_pose(-quat_rotate(q_inv, a[..., :3]), q_inv)


def to_local(pose: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """World pose -> the frame's local coordinates, T_f^-1 * T.

    Args:
        pose: (..., 7) world poses.
        frame: (..., 7) world poses of the frame, broadcastable.

    Returns:
        (..., 7) poses in the frame.
    """
    return compose(inverse(frame), pose)


def to_world(local: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """Local pose in a frame -> world, T_f * T_local. Shapes as in :func:`to_local`."""
    return compose(frame, local)


def transform_points(frame: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Map points from frame to parent. frame: (..., 7); points: (..., 3). Returns (..., 3)."""
    frame = check_pose(frame, "frame")
    return frame[..., :3] + quat_rotate(frame[..., 3:], points)


def pose_log(base: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Tangent of R^3 x S^3 at base pointing to pose.

    Returns (..., 6) = [p - p_base, Log(q_base^-1 q)]: positional difference in the
    parent frame, rotation vector in the body frame of base.
    """
    base, pose = check_pose(base, "base"), check_pose(pose, "pose")
    dq = quat_log(quat_mul(quat_conj(base[..., 3:]), pose[..., 3:]))
    dp = pose[..., :3] - base[..., :3]
    return torch.cat(torch.broadcast_tensors(dp, dq), dim=-1)


def pose_exp(base: torch.Tensor, tangent: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`pose_log`. base: (..., 7); tangent: (..., 6). Returns (..., 7)."""
    base = check_pose(base, "base")
    if tangent.shape[-1] != 6:
        raise ValueError(f"tangent must have shape (..., 6), got {tuple(tangent.shape)}")
    return make_pose(base[..., :3] + tangent[..., :3], quat_mul(base[..., 3:], quat_exp(tangent[..., 3:])))


def interpolate(a: torch.Tensor, b: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """Geodesic interpolation on R^3 x S^3: linear position, slerp rotation.

    Args:
        a, b: (..., 7) poses, broadcastable.
        t: scalar or (...,) times; 0 gives a, 1 gives b.

    Returns:
        (..., 7).
    """
    a, b = check_pose(a, "a"), check_pose(b, "b")
    t = torch.as_tensor(t, dtype=a.dtype, device=a.device)
    p = a[..., :3] + t.unsqueeze(-1) * (b[..., :3] - a[..., :3])
    return make_pose(p, quat_slerp(a[..., 3:], b[..., 3:], t))
