"""Flow priors p0 over action chunks, chosen at training time (DESIGN.md, "Numbers and priors").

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

import torch

import msgbench.geometry as g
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


def _rot_noise(shape, std: float, gen, dtype) -> torch.Tensor:
    return g.quat_exp(std * rng.randn(*shape, 3, generator=gen, dtype=dtype))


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
    B, dt = ee_local.shape[0], ee_local.dtype
    shape = (B, horizon)
    noise = lambda *s: rng.randn(*s, generator=generator, dtype=dt)  # noqa: E731
    if cfg.kind == "pose":
        center = norm.to_model("position", ee_local[:, :3])[:, None]
        pos = center + (cfg.pos_std / norm.alpha) * noise(*shape, 3)
        quat = g.quat_mul(ee_local[:, None, 3:].expand(*shape, 4), _rot_noise(shape, cfg.rot_std, generator, dt))
        grip = grip_now[:, None, None].to(dt) + cfg.grip_std * noise(*shape, 1)
        return join(pos, quat, grip)
    if cfg.kind == "standard":
        ident = torch.tensor([1.0, 0, 0, 0], dtype=dt).expand(*shape, 4)
        return join(noise(*shape, 3), g.quat_mul(ident, _rot_noise(shape, cfg.rot_std, generator, dt)),
                    noise(*shape, 1))
    if mixture is None:
        raise ValueError("the mixture prior needs MixtureData from the demos")
    idx = rng.randint(len(mixture.frames), (B,), generator=generator)
    frame = mixture.frames[idx].to(dt)[:, None]  # (B, 1, 7)
    c = mixture.center.to(dt)
    world_pos = c[:3] + mixture.pos_std * noise(*shape, 3)
    world_q = g.quat_mul(c[3:].expand(*shape, 4), _rot_noise(shape, cfg.rot_std, generator, dt))
    local = g.to_local(g.make_pose(world_pos, world_q), frame)
    grip = noise(*shape, 1)
    return join(norm.to_model("position", local[..., :3]), local[..., 3:], grip)
