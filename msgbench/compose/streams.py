"""World-frame view of one stream, the abstraction every composer works on.

A stream lives in its frame f (world pose F_f, (B, 7)) and in model units: positions
``x_model = (x_local - shift) / alpha`` with ONE isotropic alpha (``policy.units``).
Its field maps a local model-unit state to a local model-unit velocity (plus optional
progress and logvar heads). Seen from world (docs/design.md, "Conventions"):

- state: ``z_local = F_f^-1 z_world``, then positions to model units;
- velocity: ``v_world = R_f (alpha v_lin)``, body angular and gripper unchanged;
- logvar: + 2 log alpha on the position part, then ``diag(R Sigma R^T)`` (6D; 2D
  groups are isotropic and stay).

Shapes: states (B, K, T, 8) = [pos(3), quat wxyz(4), gripper(1)], velocities
(B, K, T, 7) = [linear(3), body angular(3), gripper(1)]. B envs, K particles, T horizon.
Frames (B, 7) broadcast over K and T.

Priors (``compose.priors``): :class:`GaussianPrior` (``pose``, ``standard``) or
:class:`MixturePrior` (``mixture``: one Gaussian component per demo frame pose).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch

import msgbench.geometry as g
from msgbench.compose.priors import GaussianPrior, MixturePrior
from msgbench.policy import rng
from msgbench.policy.flow import join
from msgbench.policy.priors import model_std
from msgbench.policy.units import Normalizer


@dataclasses.dataclass
class FieldOut:
    """A local field's output, model units: velocity (B, K, T, 7) (None from a heads-only
    evaluation, ``ModelField.heads``); progress (B, K, T) or None; logvar (B, K, T, L) or
    None, L = 6 or 2."""

    velocity: torch.Tensor | None
    progress: torch.Tensor | None = None
    logvar: torch.Tensor | None = None


@dataclasses.dataclass
class StreamEval:
    """A stream evaluated at a world state, world units: velocity (B, K, T, 7); progress
    (B, K, T) or None; logvar (B, K, T, L) or None."""

    velocity: torch.Tensor
    progress: torch.Tensor | None = None
    logvar: torch.Tensor | None = None


class FrameStream:
    """One stream seen from world.

    Args:
        field: ``(z_model (B, K, T, 8), t scalar tensor) -> FieldOut`` in local model units.
        frame: (B, 7) world pose of the stream's frame, wxyz.
        prior: the stream's own prior (local model units): a GaussianPrior or a MixturePrior.
        norm: the stream's position normaliser (shift, alpha); identity by default.
        name: for messages.
        dtype: the dtype the field computes in (a network's parameters); the fused
            backend runs its loop in it. Default: the frame's.
    """

    def __init__(self, field: Callable[[torch.Tensor, torch.Tensor], FieldOut], frame: torch.Tensor,
                 prior: GaussianPrior | MixturePrior, *, norm: Normalizer | None = None, name: str = "stream",
                 dtype: torch.dtype | None = None):
        self.field, self.prior, self.name = field, prior, name
        self.frame = g.check_pose(frame, "frame")
        if self.frame.ndim != 2:
            raise ValueError(f"frame must be (B, 7), got {tuple(frame.shape)}")
        self.norm = norm or Normalizer((0.0, 0.0, 0.0), 1.0)
        self.dtype = dtype or self.frame.dtype

    @property
    def _f(self) -> torch.Tensor:  # (B, 1, 1, 7): broadcasts over K, T
        return self.frame[:, None, None]

    # ------------------------------------------------------------ states
    def to_model(self, z_world: torch.Tensor) -> torch.Tensor:
        """World state (B, K, T, 8) -> local model-unit state (B, K, T, 8)."""
        local = g.to_local(z_world[..., :7], self._f.to(z_world.dtype))
        pos = self.norm.to_model("position", local[..., :3])
        return join(pos, local[..., 3:], z_world[..., 7:])

    def to_world(self, z_model: torch.Tensor) -> torch.Tensor:
        """Local model-unit state (B, K, T, 8) -> world state (B, K, T, 8)."""
        pose = torch.cat([self.norm.to_world("position", z_model[..., :3]), z_model[..., 3:7]], -1)
        return join(*g.to_world(pose, self._f.to(z_model.dtype)).split([3, 4], -1), z_model[..., 7:])

    def velocity_to_world(self, v_model: torch.Tensor) -> torch.Tensor:
        """(B, K, T, 7) model-unit local velocity -> world velocity."""
        return g.velocity_to_world(self.norm.to_world("velocity", v_model), self._f.to(v_model.dtype))

    def logvar_to_world(self, logvar: torch.Tensor) -> torch.Tensor:
        """(B, K, T, L) model-unit local logvar -> world-unit world-frame logvar."""
        L = logvar.shape[-1]
        if L not in (2, 6):
            raise ValueError(f"stream {self.name}: logvar must have 6 or 2 dims, got {L}")
        lv = self.norm.to_world("logvar", logvar, linear=slice(0, 3 if L == 6 else 1))
        return g.logvar_to_world(lv, self._f.to(lv.dtype)) if L == 6 else lv

    # ------------------------------------------------------------ evaluation
    def evaluate(self, z_world: torch.Tensor, t: torch.Tensor) -> StreamEval:
        """The stream at a shared world state: world velocity (and heads), (B, K, T, ·)."""
        out = self.field(self.to_model(z_world), torch.as_tensor(t, dtype=z_world.dtype, device=z_world.device))
        return StreamEval(
            velocity=self.velocity_to_world(out.velocity),
            progress=out.progress,
            logvar=None if out.logvar is None else self.logvar_to_world(out.logvar),
        )

    # ------------------------------------------------------------ prior
    def sample_prior_world(self, K: int, generator: rng.Generator = None) -> torch.Tensor:
        """K draws (B, K, T, 8) from this stream's prior, mapped to world."""
        return self.to_world(self.prior.sample(K, generator))

    def prior_world(self) -> tuple[torch.Tensor, torch.Tensor]:
        """World image of a Gaussian prior: mean (B, K', T, 8) (K' = 1, or K per-particle means)
        and std (3,) [pos m, rot rad, gripper]."""
        if isinstance(self.prior, MixturePrior):
            raise TypeError(f"stream {self.name}: a mixture prior has no single mean; use prior_components_world")
        return self.to_world(self.prior.particle_means()), self.prior.world_std(self.norm).to(self.prior.dtype)

    def prior_components_world(self) -> tuple[torch.Tensor, torch.Tensor]:
        """World images of the prior's components: means (B, 1, T, M, 8) (M = 1 for a
        Gaussian prior) and their shared std (3,) [pos m, rot rad, gripper]."""
        means = self.to_world(self.prior.components()).transpose(1, 2)[:, None]
        return means, self.prior.world_std(self.norm).to(self.prior.dtype)


def from_stream_model(model, frame: torch.Tensor, ee_local: torch.Tensor, grip_now: torch.Tensor, *,
                      context: torch.Tensor | None = None, cond: torch.Tensor | None = None,
                      particle_poses: torch.Tensor | None = None) -> FrameStream:
    """A FrameStream from a trained ``policy.stream.StreamModel``.

    Args:
        model: the StreamModel (velocity in model units, body-frame angular).
        frame: (B, 7) world pose of the model's frame.
        ee_local: (B, 7) EE pose in the frame (conditioning and ``pose`` prior mean).
        grip_now: (B,) current gripper.
        context: (B, C, 7) context frame poses in the frame, if the stream uses them.
        cond: optional (B, K, D) per-particle condition (virtual poses); default: the
            condition from ``ee_local`` shared by all K particles.
        particle_poses: optional (B, K, 7) per-particle EE poses in the frame (the virtual
            poses ``cond`` was made from): a ``pose`` prior is then centred on each
            particle's own pose, as in training, where the prior is always centred on the
            pose the stream is conditioned on.

    The ``pose`` and ``standard`` priors become a :class:`GaussianPrior`, ``mixture`` a
    :class:`MixturePrior` with one component per demo frame pose.
    """
    pc = model.cfg.prior
    B, T = ee_local.shape[0], model.cfg.horizon
    dt, dev = ee_local.dtype, ee_local.device
    if pc.kind == "pose":
        poses = ee_local[:, None] if particle_poses is None else particle_poses.to(dt)  # (B, K', 7)
        K = poses.shape[1]
        center = model.norm.to_model("position", poses[..., :3])
        mean = join(center[:, :, None].expand(B, K, T, 3), poses[:, :, None, 3:].expand(B, K, T, 4),
                    grip_now.to(dt)[:, None, None, None].expand(B, K, T, 1))
        prior = GaussianPrior(mean[:, 0] if particle_poses is None else mean, *model_std(pc, model.norm))
    elif pc.kind == "standard":
        mean = torch.zeros(B, T, 8, dtype=dt, device=dev)
        mean[..., 3] = 1.0
        prior = GaussianPrior(mean, *model_std(pc, model.norm))
    elif pc.kind == "mixture":
        prior = mixture_prior(model, B, dt, dev)
    else:
        raise ValueError(f"stream {model.name}: unknown prior {pc.kind!r}")
    base = model.condition(ee_local, grip_now, context) if cond is None else None
    dtype = next(model.parameters()).dtype
    return FrameStream(ModelField(model, base, cond), frame, prior, norm=model.norm, name=model.name, dtype=dtype)


def mixture_prior(model, B: int, dtype: torch.dtype, device: torch.device | str | None = None) -> MixturePrior:
    """A ``mixture``-prior StreamModel's prior as a MixturePrior, (B, M, T, 8) local model units,
    on ``device`` (the demo frame poses are moved there; None: where they are).

    ``policy.priors.sample_prior`` draws a world pose N(center, pos_std^2 I) with body
    rotation noise Exp(N(0, rot_std^2 I)) about the center's rotation, and maps it into a
    demo frame pose F_k drawn uniformly: component k is the isotropic Gaussian around
    F_k^-1 center (positions then in model units), with gripper N(0, 1).
    """
    mix = model.mixture
    if mix is None:
        raise ValueError(f"stream {model.name}: a mixture-prior stream needs its MixtureData (demo frame poses)")
    frames = mix.frames.to(device=device, dtype=dtype)
    local = g.to_local(mix.center.to(frames.device, dtype).expand(len(frames), 7), frames)  # (M, 7)
    T = model.cfg.horizon
    zero = torch.zeros(len(frames), 1, dtype=dtype, device=frames.device)
    means = join(model.norm.to_model("position", local[:, :3]), local[:, 3:], zero)
    means = means[None, :, None].expand(B, len(frames), T, 8)
    return MixturePrior(means, *model_std(model.cfg.prior, model.norm, mix))


class ModelField:
    """A StreamModel as a FrameStream field: ``(z (B, K, T, 8), t) -> FieldOut``, model units.

    base: (B, D) one condition for all K particles, or cond: (B, K, D) per particle."""

    def __init__(self, model, base: torch.Tensor | None, cond: torch.Tensor | None):
        self.model, self.base, self.cond = model, base, cond
        self._flat: dict = {}

    def conditions(self, B: int, K: int) -> torch.Tensor:
        """(B * K, D) network conditions (made once per shape: a composer asks at every step)."""
        if (B, K) not in self._flat:
            c = self.base[:, None].expand(B, K, self.base.shape[-1]) if self.cond is None else self.cond
            self._flat[B, K] = c.reshape(B * K, -1)
        return self._flat[B, K]

    def __call__(self, z: torch.Tensor, t: torch.Tensor) -> FieldOut:
        B, K, T = z.shape[:3]
        out = self.model(z.reshape(B * K, T, z.shape[-1]), t, self.conditions(B, K))
        return FieldOut(out.velocity.reshape(B, K, T, 7), out.progress.reshape(B, K, T),
                        out.logvar.reshape(B, K, T, -1))

    def heads(self, z: torch.Tensor, t: torch.Tensor) -> FieldOut:
        """Progress and logvar only (velocity None): the model's heads without its velocity network."""
        B, K, T = z.shape[:3]
        prog, lv = self.model.forward_heads(z.reshape(B * K, T, z.shape[-1]), t, self.conditions(B, K))
        return FieldOut(None, prog.reshape(B, K, T), lv.reshape(B, K, T, -1))
