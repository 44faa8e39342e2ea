"""Riemannian flow matching on (R^3 x S^3 x R)^T: the geodesic path, its velocity, Euler steps.

A flow state is (..., T, 8) = [position(3), quaternion wxyz(4), gripper(1)]; a velocity
is (..., T, 7) = [linear(3), body angular(3), gripper(1)]. Time runs from t=0 (prior)
to t=1 (data): ``x_t = (1-t) x0 + t x1``, ``q_t = q0 Exp(t Log(q0^-1 q1))``, with the
constant target velocity ``(x1 - x0, Log(q0^-1 q1), g1 - g0)`` (docs/design.md).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

import msgbench.geometry as g

STATE_DIM = 8
VEL_DIM = 7
# Euler steps from prior to data, unless a suite or policy says otherwise: the best of 5, 10
# and 20 on validation seeds for a single stream, the ensemble and flow composition
# (benchmarks/tune.py, docs/tuning/tune.json). Under a corrector see compose.config.
STEPS = 5


def split(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(..., 8) -> position (..., 3), quaternion (..., 4), gripper (..., 1)."""
    if z.shape[-1] != STATE_DIM:
        raise ValueError(f"a flow state must be (..., {STATE_DIM}), got {tuple(z.shape)}")
    return z[..., :3], z[..., 3:7], z[..., 7:]


def join(pos: torch.Tensor, quat: torch.Tensor, grip: torch.Tensor) -> torch.Tensor:
    return torch.cat([pos, quat, grip], dim=-1)


def geodesic(z0: torch.Tensor, z1: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Point at time t on the geodesic from z0 to z1. z: (..., T, 8); t: (...,) in [0, 1]."""
    p0, q0, g0 = split(z0)
    p1, q1, g1 = split(z1)
    tt = t[..., None, None]
    delta = g.quat_log(g.quat_mul(g.quat_conj(q0), q1))
    q = g.quat_mul(q0, g.quat_exp(tt * delta))
    return join(p0 + tt * (p1 - p0), q, g0 + tt * (g1 - g0))


def target_velocity(z0: torch.Tensor, z1: torch.Tensor) -> torch.Tensor:
    """The constant velocity of the geodesic: (..., T, 7), body-frame angular part."""
    p0, q0, g0 = split(z0)
    p1, q1, g1 = split(z1)
    return torch.cat([p1 - p0, g.quat_log(g.quat_mul(g.quat_conj(q0), q1)), g1 - g0], dim=-1)


def euler_step(z: torch.Tensor, v: torch.Tensor, dt: float | torch.Tensor) -> torch.Tensor:
    """One Euler step on the manifold: positions and gripper add, rotations exp-map."""
    p, q, gr = split(z)
    if v.shape[-1] != VEL_DIM:
        raise ValueError(f"a velocity must be (..., {VEL_DIM}), got {tuple(v.shape)}")
    dt = torch.as_tensor(dt, dtype=z.dtype, device=z.device)
    if dt.ndim:
        dt = dt[..., None, None]
    q_next = g.quat_mul(q, g.quat_exp(dt * v[..., 3:6]))
    return join(p + dt * v[..., :3], q_next / q_next.norm(dim=-1, keepdim=True), gr + dt * v[..., 6:])


def time_grid(steps: int, dtype=torch.float64, device: torch.device | str | None = None) -> torch.Tensor:
    """steps + 1 equally spaced flow times from 0 to 1 (on ``device``; None: the default device)."""
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    return torch.linspace(0.0, 1.0, steps + 1, dtype=dtype, device=device)


def integrate(velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], z0: torch.Tensor, *,
              steps: int) -> torch.Tensor:
    """Euler-integrate ``dz/dt = velocity(z, t)`` from t=0 to t=1 in ``steps`` steps.

    Args:
        velocity: callable (z (..., T, 8), t scalar tensor) -> (..., T, 7).
        z0: (..., T, 8) prior sample.
        steps: number of Euler steps; required, there is no default here.
    """
    ts = time_grid(steps, z0.dtype, z0.device)
    z = z0
    for i in range(steps):
        z = euler_step(z, velocity(z, ts[i]), ts[i + 1] - ts[i])
    return z
