"""The reference backend: each stream through its own maps, every rotation through ``msgbench.geometry``.

It is the plain reading of the backend protocol (``backend``): a state goes to stream f's
model units by ``FrameStream.to_model``, a velocity to world by ``FrameStream.velocity_to_world``
(``policy.units`` and ``geometry.tangent``), the loop runs in the priors' dtype (float64)
around the fields. It serves any FrameStreams (frames of different batch sizes
included); ``composers.compose`` runs the fused backend (``fused``) where it can, and the
tests hold the two equal (``compose(..., impl="reference")``).
"""

from __future__ import annotations

import torch

import msgbench.geometry as g
from msgbench.compose.backend import Backend
from msgbench.compose.scores import mixture_scores
from msgbench.geometry import quaternion
from msgbench.policy.flow import euler_step


class ReferenceBackend(Backend):
    """The backend protocol over FrameStreams, one stream at a time."""

    quat = quaternion

    def __init__(self, streams):
        super().__init__(streams, streams[0].prior.dtype)

    def _per_stream(self, x: torch.Tensor, fn) -> torch.Tensor:
        """``fn(stream f, x[..., min(f, F'-1), :])`` stacked over f: (..., F, ·)."""
        last = x.shape[-2] - 1
        return torch.stack([fn(s, x[..., min(f, last), :]) for f, s in enumerate(self.streams)], dim=-2)

    def to_model(self, Z: torch.Tensor) -> torch.Tensor:
        return self._per_stream(Z, lambda s, z: s.to_model(z))

    def to_world(self, zm: torch.Tensor) -> torch.Tensor:
        return self._per_stream(zm, lambda s, z: s.to_world(z))

    def velocity_to_world(self, v: torch.Tensor) -> torch.Tensor:
        return self._per_stream(v, lambda s, x: s.velocity_to_world(x))

    def logvar_to_world(self, lv: torch.Tensor) -> torch.Tensor:
        return self._per_stream(lv, lambda s, x: s.logvar_to_world(x))

    def euler(self, z: torch.Tensor, v: torch.Tensor, dt: float) -> torch.Tensor:
        return euler_step(z, v, dt)

    def fixed_left(self, q: torch.Tensor):
        return lambda p: g.quat_mul(q, p)

    def source_noise(self, scale: torch.Tensor):
        frame = self.streams[0].frame[:, None, None, None].to(self.dtype)  # (B, 1, 1, 1, 7)
        scale = scale.to(self.dtype)
        return lambda eps: g.velocity_to_world(eps, frame) * scale


__all__ = ["ReferenceBackend", "mixture_scores"]
