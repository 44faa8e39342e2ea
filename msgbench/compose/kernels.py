"""Quaternion and pose kernels for the fused backend's hot loops (wxyz, batched, no validation).

``msgbench.geometry`` is the reference: it validates its inputs and goes through roma's
xyzw functions, which costs 30 to 60 us per call at the composers' sizes (B K T = 16
poses). Inside the Euler loops those calls added up to about the network's own cost, so
these kernels do the same maths in a handful of tensor ops each. The module has
``geometry.quaternion``'s names (``quat_mul``, ``quat_exp``, ``quat_log``, ``quat_conj``), so
either module serves as a backend's quaternion operations. ``tests/test_compose.py`` checks
each kernel against ``msgbench.geometry``.

Rules they follow: quaternions are unit wxyz; tangents are body-frame rotation vectors;
``Log`` takes the shortest arc, so q and -q agree.
"""

from __future__ import annotations

import math
from functools import cache

import torch

import msgbench.geometry as g


@cache
def _hamilton_table(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(16, 4): row 4 j + k holds e_j * e_k, so ``a * b = outer(a, b).flatten() @ table``.

    Built from ``geometry.quat_mul`` on the basis quaternions: no hand-typed signs. Its
    entries are 0 and +-1, the same on every device; one table per (dtype, device)."""
    eye = torch.eye(4, dtype=torch.float64, device=device)
    table = g.quat_mul(eye[:, None, :].expand(4, 4, 4), eye[None, :, :].expand(4, 4, 4))
    return table.reshape(16, 4).to(dtype)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b. a, b: (..., 4) wxyz, broadcastable -> (..., 4)."""
    outer = (a.unsqueeze(-1) * b.unsqueeze(-2)).flatten(-2)
    return outer @ _hamilton_table(outer.dtype, outer.device)


def left_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz -> (..., 4, 4) L with ``L @ p = q * p`` (for a q that stays fixed)."""
    table = _hamilton_table(q.dtype, q.device).reshape(4, 4, 4)  # [j, k, i]
    return torch.einsum("...j,jki->...ik", q, table)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz -> its conjugate (the inverse of a unit quaternion)."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_exp(omega: torch.Tensor) -> torch.Tensor:
    """Exp map. omega: (..., 3) rotation vector, radians -> (..., 4) wxyz unit.

    ``[cos(theta/2), omega sin(theta/2) / theta]``; torch.sinc keeps it exact at 0."""
    theta = torch.linalg.vector_norm(omega, dim=-1, keepdim=True)
    return torch.cat([torch.cos(0.5 * theta), omega * (0.5 * torch.sinc(theta / (2 * math.pi)))], dim=-1)


def quat_log(q: torch.Tensor) -> torch.Tensor:
    """Log map on the shortest arc. q: (..., 4) wxyz unit -> (..., 3) rotation vector, |.| <= pi.

    ``2 atan2(|v|, |w|) / |v|`` is accurate for every |v| > 0 (atan2 keeps its relative
    precision for tiny arguments); at |v| = 0 the vector part is 0 and so is the result."""
    w, v = q[..., :1], q[..., 1:]
    v = torch.where(w < 0, -v, v)
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    return v * (2.0 * torch.atan2(n, w.abs()) / n.clamp_min(torch.finfo(q.dtype).tiny))


def to_local(pose: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """World pose -> the frame's coordinates (``geometry.to_local``). pose, frame: (..., 7) wxyz,
    broadcastable, unit quaternions."""
    inv = quat_conj(frame[..., 3:])
    d = pose[..., :3] - frame[..., :3]
    rotated = quat_mul(quat_mul(inv, torch.cat([torch.zeros_like(d[..., :1]), d], -1)), frame[..., 3:])
    return torch.cat([rotated[..., 1:], quat_mul(inv, pose[..., 3:])], dim=-1)


def normalise(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) -> unit quaternions (no zero check: inputs are products of unit quaternions)."""
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


def euler(z: torch.Tensor, v: torch.Tensor, dt: float | torch.Tensor) -> torch.Tensor:
    """One Euler step on (R^3 x S^3 x R): ``policy.flow.euler_step`` without its checks.

    z: (..., 8) [pos, quat wxyz, gripper]; v: (..., 7) [linear, body angular, gripper];
    broadcastable; dt: a float or a tensor broadcastable against (..., 1)."""
    dv = v * dt
    q = normalise(quat_mul(z[..., 3:7], quat_exp(dv[..., 3:6])))
    return torch.cat([z[..., :3] + dv[..., :3], q, z[..., 7:] + dv[..., 6:]], dim=-1)
