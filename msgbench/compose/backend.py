"""What the solvers ask of F streams: the backend protocol, and the part both backends share.

The solvers (``solvers``) hold the composers' control flow; a backend answers for the F
streams, in two dtypes: ``dtype``, the one the solver's loop runs in, and ``out``, the
priors' dtype, in which z0, the final weights and the result are computed. Shapes: world
states Z (B, K, T, F', 8) with F' in {1, F} (one shared state, or one per stream); model
states (B, K, T, F, 8), stream f in its own frame and units; velocities (..., F, 7).

- ``to_model(Z)`` / ``to_world(zm)``: states between world and each stream's model units;
  a (B, K', T, F', 8) input (F' = 1: one state read by every stream) gives (..., F, 8).
- ``velocity_to_world(v)``, ``logvar_to_world(lv)``: ``policy.units``' rules, then the
  frame (``v_world = R_f (alpha v)``; 6D logvars ``diag(R Sigma R^T)``).
- ``evaluate(zm, t, heads=, velocity=)``: the fields at model states, model units.
- ``euler(z, v, dt)``: one Euler step on (R^3 x S^3 x R).
- ``quat``: the quaternion operations (``quat_mul``, ``quat_exp``, ``quat_log``,
  ``quat_conj``; wxyz), a module: ``msgbench.geometry.quaternion`` or ``kernels``.
- ``fixed_left(q)``: ``p -> q * p`` for a q that stays fixed during a call.
- ``source_noise(scale)``: ``eps -> scale * (R_0 eps_lin, eps_rot, eps_grip)``, unit noise
  in stream 0's (the source's) frame, so the Langevin sampler stays equivariant.
- ``device``: where the streams' frames are, and with them every tensor of the call.

Implemented by ``reference.ReferenceBackend`` (per stream, through ``msgbench.geometry``)
and ``fused.FusedBackend`` (batched frame maps, the loop in the fields' float32).
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from types import ModuleType

import torch

from msgbench.compose.batched import evaluate_fields

HEADS = ("progress", "logvar")


class Backend(abc.ABC):
    """The shared part: the streams, the dtypes, the device and the evaluation of the fields.

    Args:
        streams: F FrameStreams (``compose.streams``), stream 0 the source.
        dtype: the solver loop's dtype.
    """

    quat: ModuleType

    def __init__(self, streams, dtype: torch.dtype):
        self.streams = list(streams)
        self.F = len(self.streams)
        self.dtype = dtype
        self.out = self.streams[0].prior.dtype
        self.device = self.streams[0].frame.device
        self._times: dict[float, torch.Tensor] = {}

    def time(self, t: float) -> torch.Tensor:
        """Flow time t as a scalar tensor of the loop's dtype (made once per value)."""
        if t not in self._times:
            self._times[t] = torch.tensor(t, dtype=self.dtype, device=self.device)
        return self._times[t]

    def evaluate(self, zm: torch.Tensor, t: float, *, heads: tuple = HEADS, velocity: bool = True):
        """The F fields at model states zm (B, K, T, F, 8), flow time t: velocity (B, K, T, F, 7)
        (None unless ``velocity``), progress (B, K, T, F) and logvar (B, K, T, F, L), model
        units, each None unless named in ``heads`` and given by every field."""
        return evaluate_fields(self.streams, zm, self.time(t), heads=heads, velocity=velocity)

    # ------------------------------------------------------------ given by each backend (see the module doc)
    @abc.abstractmethod
    def to_model(self, Z: torch.Tensor) -> torch.Tensor:
        """World states Z (B, K', T, F' in {1, F}, 8) -> model states (..., F, 8), stream f in its own units."""

    @abc.abstractmethod
    def to_world(self, zm: torch.Tensor) -> torch.Tensor:
        """Model states (..., F, 8) -> world states (..., F, 8)."""

    @abc.abstractmethod
    def velocity_to_world(self, v: torch.Tensor) -> torch.Tensor:
        """Model-unit velocities (..., F, 7) -> world (``v_world = R_f (alpha v)``)."""

    @abc.abstractmethod
    def logvar_to_world(self, lv: torch.Tensor) -> torch.Tensor:
        """Model-unit log variances (..., F, L) -> world units and frame (6D: ``diag(R Sigma R^T)``)."""

    @abc.abstractmethod
    def euler(self, z: torch.Tensor, v: torch.Tensor, dt: float) -> torch.Tensor:
        """One Euler step of states z (..., 8) along body-frame velocities v (..., 7) on R^3 x S^3 x R."""

    @abc.abstractmethod
    def fixed_left(self, q: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
        """``p -> q * p`` for a quaternion q that stays fixed during a call."""

    @abc.abstractmethod
    def source_noise(self, scale: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
        """``eps -> scale * (R_0 eps_lin, eps_rot, eps_grip)``: unit noise in the source stream's frame."""
