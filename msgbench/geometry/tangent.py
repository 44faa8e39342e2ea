"""Frame changes of tangent quantities on R^3 x S^3: velocities and diagonal variances.

Convention (docs/design.md): rotation tangents are body-frame rotation vectors, which a
frame applied on the left leaves unchanged. So a frame change rotates only the
linear part: ``v_world = R_f v_local``, ``omega_world = omega_local``; position
variances map as ``diag(R_f Sigma R_f^T)`` and rotation variances stay.
"""

from __future__ import annotations

import torch

from msgbench.geometry.pose import check_pose
from msgbench.geometry.quaternion import quat_conj, quat_rotate, quat_to_matrix


def _check_last(x: torch.Tensor, n: int, name: str) -> None:
    if not isinstance(x, torch.Tensor) or x.ndim == 0 or x.shape[-1] < n:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must have shape (..., >= {n}), got {shape}")


def velocity_to_world(v_local: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """Local tangent velocity -> world.

    Args:
        v_local: (..., 6 + E): [linear (m/s), body angular (rad/s), extra Euclidean
            dims such as the gripper, passed through].
        frame: (..., 7) world pose of the frame, broadcastable.

    Returns:
        (..., 6 + E).
    """
    _check_last(v_local, 6, "v_local")
    frame = check_pose(frame, "frame")
    lin = quat_rotate(frame[..., 3:], v_local[..., :3])
    rest = v_local[..., 3:].expand(*lin.shape[:-1], v_local.shape[-1] - 3)
    return torch.cat([lin, rest], dim=-1)


def velocity_to_local(v_world: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """World tangent velocity -> the frame's local coordinates. Inverse of :func:`velocity_to_world`."""
    _check_last(v_world, 6, "v_world")
    frame = check_pose(frame, "frame")
    lin = quat_rotate(quat_conj(frame[..., 3:]), v_world[..., :3])
    rest = v_world[..., 3:].expand(*lin.shape[:-1], v_world.shape[-1] - 3)
    return torch.cat([lin, rest], dim=-1)


def _rotate_diag_var(var: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    # diag(R diag(var) R^T)_i = sum_j R_ij^2 var_j
    r2 = quat_to_matrix(q).square()
    return (r2 @ var.unsqueeze(-1)).squeeze(-1)


def variance_to_world(var_local: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """Diagonal variances of a local pose -> world (the diagonal of the rotated covariance).

    Args:
        var_local: (..., 6 + E): [position (m^2), body rotation (rad^2), extra dims].
        frame: (..., 7) world pose of the frame, broadcastable.

    Returns:
        (..., 6 + E), non-negative where the input is.
    """
    _check_last(var_local, 6, "var_local")
    frame = check_pose(frame, "frame")
    shape = torch.broadcast_shapes(var_local.shape[:-1], frame.shape[:-1])
    pos = _rotate_diag_var(var_local[..., :3].expand(*shape, 3), frame[..., 3:].expand(*shape, 4))
    rest = var_local[..., 3:].expand(*shape, var_local.shape[-1] - 3)
    return torch.cat([pos, rest], dim=-1)


def logvar_to_world(logvar_local: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """Log variances, local -> world, through :func:`variance_to_world`. Shapes as there."""
    return variance_to_world(logvar_local.exp(), frame).log()
