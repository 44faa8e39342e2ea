"""Unit quaternions in wxyz order, batched torch, differentiable.

roma works in xyzw; we convert only inside this module. Tangent vectors are
rotation vectors in the body frame: ``q_next = q * Exp(omega)``.
"""

from __future__ import annotations

import roma
import torch

_ZERO_NORM = 1e-8


def check_quat(q: torch.Tensor, name: str = "q") -> torch.Tensor:
    """Validate and normalise quaternions.

    Args:
        q: (..., 4) wxyz. Non-unit quaternions are normalised.
        name: argument name used in error messages.

    Returns:
        (..., 4) unit quaternions, wxyz.

    Raises:
        TypeError: q is not a floating tensor.
        ValueError: the last dim is not 4, or a quaternion has zero norm.
    """
    if not isinstance(q, torch.Tensor) or not q.is_floating_point():
        raise TypeError(f"{name} must be a floating torch tensor, got {type(q).__name__}")
    if q.ndim == 0 or q.shape[-1] != 4:
        raise ValueError(f"{name} must have shape (..., 4) wxyz, got {tuple(q.shape)}")
    norm = torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    if bool((norm < _ZERO_NORM).any()):
        raise ValueError(f"{name} contains a zero quaternion; a rotation needs a non-zero norm")
    return q / norm


def wxyz_to_xyzw(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz -> (..., 4) xyzw."""
    return roma.quat_wxyz_to_xyzw(q)


def xyzw_to_wxyz(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) xyzw -> (..., 4) wxyz."""
    return roma.quat_xyzw_to_wxyz(q)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b. a, b: (..., 4) wxyz, broadcastable. Returns (..., 4) wxyz."""
    a, b = torch.broadcast_tensors(a, b)
    return xyzw_to_wxyz(roma.quat_product(wxyz_to_xyzw(a), wxyz_to_xyzw(b)))


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate, the inverse of a unit quaternion. q: (..., 4) wxyz."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors. q: (..., 4) wxyz unit; v: (..., 3); broadcastable. Returns (..., 3)."""
    shape = torch.broadcast_shapes(q.shape[:-1], v.shape[:-1])
    q = q.expand(*shape, 4)
    v = v.expand(*shape, 3)
    w, u = q[..., :1], q[..., 1:]
    # v' = v + 2w (u x v) + 2 u x (u x v): no matrix, cheap and batched.
    uv = torch.cross(u, v, dim=-1)
    return v + 2.0 * (w * uv + torch.cross(u, uv, dim=-1))


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """q: (..., 4) wxyz unit -> (..., 3, 3) rotation matrices."""
    return roma.unitquat_to_rotmat(wxyz_to_xyzw(q))


def matrix_to_quat(m: torch.Tensor) -> torch.Tensor:
    """m: (..., 3, 3) rotation matrices -> (..., 4) wxyz, w >= 0."""
    return canonical(xyzw_to_wxyz(roma.rotmat_to_unitquat(m)))


def quat_exp(omega: torch.Tensor) -> torch.Tensor:
    """Exp map. omega: (..., 3) rotation vector, radians. Returns (..., 4) wxyz unit."""
    return xyzw_to_wxyz(roma.rotvec_to_unitquat(omega))


def quat_log(q: torch.Tensor) -> torch.Tensor:
    """Log map on the shortest arc. q: (..., 4) wxyz unit. Returns (..., 3) rotvec, |.| <= pi.

    q and -q give the same result.
    """
    return roma.unitquat_to_rotvec(wxyz_to_xyzw(q), shortest_arc=True)


def canonical(q: torch.Tensor) -> torch.Tensor:
    """Pick the w >= 0 hemisphere. q: (..., 4) wxyz."""
    sign = torch.where(q[..., :1] < 0, -1.0, 1.0).to(q.dtype)
    return q * sign


def align_hemisphere(q: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Flip q to the hemisphere of ref (dot(q, ref) >= 0). q, ref: (..., 4) wxyz, broadcastable."""
    dot = (q * ref).sum(-1, keepdim=True)
    return q * torch.where(dot < 0, -1.0, 1.0).to(q.dtype)


def quat_slerp(q0: torch.Tensor, q1: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """Geodesic interpolation q0 * Exp(t * Log(q0^-1 q1)) on the shortest arc.

    Args:
        q0, q1: (..., 4) wxyz unit, broadcastable.
        t: scalar or (...,) interpolation times; 0 gives q0, 1 gives q1.

    Returns:
        (..., 4) wxyz unit.
    """
    t = torch.as_tensor(t, dtype=q0.dtype, device=q0.device)
    delta = quat_log(quat_mul(quat_conj(q0), q1))
    return quat_mul(q0, quat_exp(t.unsqueeze(-1) * delta))


def quat_angle(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations, radians in [0, pi]. a, b: (..., 4) wxyz unit."""
    return torch.linalg.vector_norm(quat_log(quat_mul(quat_conj(a), b)), dim=-1)
