"""Flow priors p0 over action chunks, chosen at training time (docs/design.md, "Numbers and priors").

All priors sample flow states (B, T, 8) in the stream's MODEL units (local frame,
normalised positions); their scales are given in WORLD units and converted once.

- ``pose``: isotropic Gaussian around the current EE pose in the frame, replicated
  over the horizon: position std s_p (m), rotation Exp(N(0, s_r^2 I)) in the body
  frame, gripper N(current, s_g^2). Isotropic Gaussians map exactly between frames.
- ``standard``: position N(0, I) in model units, rotation Exp(N(0, s_r^2 I)) around
  the identity, gripper N(0, 1).
- ``mixture``: a world Gaussian (``pose``-shaped around the demos' mean EE pose, with
  the demo spread as its position std) mapped into the frame through a frame pose drawn
  from the demos: a mixture with one component per demo frame pose.
"""

from __future__ import annotations

import dataclasses
from types import ModuleType

import torch

import msgbench.geometry as g
from msgbench.geometry import quaternion
from msgbench.policy import rng
from msgbench.policy.flow import join
from msgbench.policy.units import Normalizer

PRIORS = ("pose", "standard", "mixture")


@dataclasses.dataclass(frozen=True)
class PriorConfig:
    """kind: pose | standard | mixture. Stds in world units: metres, radians, gripper units."""

    kind: str = "pose"
    pos_std: float = 0.05
    rot_std: float = 0.2
    grip_std: float = 0.3

    def __post_init__(self) -> None:
        if self.kind not in PRIORS:
            raise ValueError(f"prior must be one of {', '.join(PRIORS)}, got {self.kind!r}")
        for name in ("pos_std", "rot_std", "grip_std"):
            if not getattr(self, name) > 0:
                raise ValueError(f"prior {name} must be > 0, got {getattr(self, name)}")


@dataclasses.dataclass
class MixtureData:
    """What the mixture prior needs from the demos, in world units.

    frames: (M, 7) frame poses seen in the demos (one mixture component each);
    center: (7,) mean world EE pose; pos_std: world position std (m).
    """

    frames: torch.Tensor
    center: torch.Tensor
    pos_std: float


def perturb(mean: torch.Tensor, eps: torch.Tensor, pos_std: float, rot_std: float, grip_std: float, *,
            quat: ModuleType = quaternion) -> torch.Tensor:
    """Isotropic draws around flow states: THE prior draw of msgbench (training, single
    streams and every composer draw through it).

    Args:
        mean: (..., 8) states [pos, quat wxyz, gripper], broadcastable against eps.
        eps: (..., 7) unit normal noise [pos(3), body rotation(3), gripper(1)].
        pos_std, rot_std, grip_std: stds in the units of ``mean`` (model units, radians).
        quat: the quaternion operations (``geometry.quaternion``, or the composers' kernels).

    Returns:
        (..., 8): ``pos + s_p eps``, ``q Exp(s_r eps)`` (body frame), ``grip + s_g eps``.
    """
    q = quat.quat_mul(mean[..., 3:7].expand(*eps.shape[:-1], 4), quat.quat_exp(rot_std * eps[..., 3:6]))
    return join(mean[..., :3] + pos_std * eps[..., :3], q, mean[..., 7:] + grip_std * eps[..., 6:])


def model_std(cfg: PriorConfig, norm: Normalizer, mixture: MixtureData | None = None) -> tuple[float, float, float]:
    """The prior's stds (position, rotation, gripper) in the stream's model units.

    ``pose``: the configured world stds; ``standard``: N(0, I) positions and gripper;
    ``mixture``: the demos' position spread (the gripper is N(0, 1) there too)."""
    if cfg.kind == "standard":
        return 1.0, cfg.rot_std, 1.0
    world_pos, grip = (cfg.pos_std, cfg.grip_std) if cfg.kind == "pose" else (mixture.pos_std, 1.0)
    world = torch.tensor([world_pos], dtype=torch.float64)  # cpu: one number through policy.units, returned as a float
    return float(norm.to_model("std", world, linear=slice(0, 1))), cfg.rot_std, grip


def sample_prior(cfg: PriorConfig, norm: Normalizer, ee_local: torch.Tensor, grip_now: torch.Tensor,
                 horizon: int, *, generator: rng.Generator = None,
                 mixture: MixtureData | None = None) -> torch.Tensor:
    """Draw z0 (B, T, 8) in model units.

    Args:
        ee_local: (B, 7) current EE pose in the stream's frame, metres (used by ``pose``).
        grip_now: (B,) current gripper command.
        horizon: T.
        mixture: required for ``mixture``.
    """
    B, dt, dev = ee_local.shape[0], ee_local.dtype, ee_local.device
    if cfg.kind == "mixture" and mixture is None:
        raise ValueError("the mixture prior needs MixtureData from the demos")
    shape = (B, horizon)
    idx = rng.randint(len(mixture.frames), (B,), generator=generator, device=dev) if cfg.kind == "mixture" else None
    # three draws in this order (position, rotation, gripper): trained streams were seeded so
    eps = torch.cat([rng.randn(*shape, n, generator=generator, dtype=dt, device=dev) for n in (3, 3, 1)], dim=-1)
    std = model_std(cfg, norm, mixture)
    if cfg.kind == "pose":
        center = norm.to_model("position", ee_local[:, :3])
        mean = join(center, ee_local[:, 3:], grip_now[:, None].to(dt))[:, None]
        return perturb(mean, eps, *std)
    if cfg.kind == "standard":
        mean = torch.tensor([0.0, 0, 0, 1, 0, 0, 0, 0], dtype=dt, device=dev)
        return perturb(mean, eps, *std)
    # mixture: a world draw around the demos' centre, read in a demo frame pose
    center = torch.cat([mixture.center.to(dev, dt), torch.zeros(1, dtype=dt, device=dev)])
    world = perturb(center, eps, mixture.pos_std, cfg.rot_std, 1.0)
    local = g.to_local(world[..., :7], mixture.frames.to(dev, dt)[idx][:, None])
    return join(norm.to_model("position", local[..., :3]), local[..., 3:], world[..., 7:])
