"""Quaternion and pose kernels for the composers' hot loops (wxyz, batched, no validation).

``msgbench.geometry`` is the reference: it validates its inputs and goes through roma's
xyzw functions, which costs 30 to 60 us per call at the composers' sizes (B K T = 16
poses). Inside the Euler loops those calls added up to about the network's own cost, so
these kernels do the same maths in a handful of tensor ops each. ``tests/test_compose.py``
checks each one against ``msgbench.geometry``.

Rules they follow: quaternions are unit wxyz; tangents are body-frame rotation vectors;
``Log`` takes the shortest arc, so q and -q agree.
"""

from __future__ import annotations

import math
from functools import cache

import torch

import msgbench.geometry as g


@cache
def _hamilton_table(dtype: torch.dtype) -> torch.Tensor:
    """(16, 4): row 4 j + k holds e_j * e_k, so ``a * b = outer(a, b).flatten() @ table``.

    Built from ``geometry.quat_mul`` on the basis quaternions: no hand-typed signs."""
    eye = torch.eye(4, dtype=torch.float64)
    table = g.quat_mul(eye[:, None, :].expand(4, 4, 4), eye[None, :, :].expand(4, 4, 4))
    return table.reshape(16, 4).to(dtype)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b. a, b: (..., 4) wxyz, broadcastable -> (..., 4)."""
    outer = (a.unsqueeze(-1) * b.unsqueeze(-2)).flatten(-2)
    return outer @ _hamilton_table(outer.dtype)


def left_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz -> (..., 4, 4) L with ``L @ p = q * p`` (for a q that stays fixed)."""
    table = _hamilton_table(q.dtype).reshape(4, 4, 4)  # [j, k, i]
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


def karcher_mean(q: torch.Tensor, w: torch.Tensor, *, iters: int = 20, tol: float = 1e-9) -> torch.Tensor:
    """Per-axis weighted tangent (Karcher) mean of rotations: ``geometry.weighted_pose_mean``'s
    rotation part, without its input checks.

    Args:
        q: (..., N, 4) wxyz unit.
        w: (..., N, 3) non-negative, summing to 1 over N per axis (broadcastable).
        iters, tol: as ``weighted_pose_mean`` (stop when the largest update, radians,
            falls below tol).

    Returns:
        (..., 4): starts from the sample of largest total weight.
    """
    w = w.expand(*q.shape[:-1], 3)
    lead = w.sum(-1).argmax(dim=-1, keepdim=True)
    mean = torch.gather(q, -2, lead.unsqueeze(-1).expand(*lead.shape, 4)).squeeze(-2)
    for _ in range(iters):
        step = (w * quat_log(quat_mul(quat_conj(mean).unsqueeze(-2), q))).sum(-2)
        mean = quat_mul(mean, quat_exp(step))
        if float(step.detach().abs().max()) < tol:
            break
    return mean


def weighted_state_mean(states: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Per-dimension weighted mean of flow states over streams (``composers.weighted_state_mean``).

    states: (..., F, 8) [pos, quat wxyz, gripper]; w: (..., F, 7) over [x, y, z, rx, ry, rz,
    gripper], non-negative, broadcastable -> (..., 8).

    Raises:
        ValueError: a negative weight, or a dimension whose weights sum to 0.
    """
    w = w.to(states.dtype).expand(*states.shape[:-1], 7)
    total = w.sum(-2, keepdim=True)
    if bool((w < 0).any()) or bool((total[..., :6] <= 0).any()):
        raise ValueError("weights must be non-negative, with a positive total over the streams per pose dimension")
    w = w / total.clamp_min(1e-12)
    lin = (w[..., [0, 1, 2, 6]] * states[..., [0, 1, 2, 7]]).sum(-2)
    q = karcher_mean(states[..., 3:7], w[..., 3:6])
    return torch.cat([lin[..., :3], q, lin[..., 3:]], dim=-1)
