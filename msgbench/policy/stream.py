"""One stream: a conditional flow model of EE action chunks in one frame of one skill.

Configuration (what to build) lives in :class:`StreamConfig`; :class:`StreamModel`
holds the network, the normaliser, the prior and the demo-derived statistics, and
turns between model units and local poses.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import nn

import msgbench.geometry as g
from msgbench.policy import rng
from msgbench.policy.api import HORIZON
from msgbench.policy.flow import integrate, join, split
from msgbench.policy.network import NetConfig, build_network
from msgbench.policy.priors import MixtureData, PriorConfig, sample_prior
from msgbench.policy.units import Normalizer
from msgbench.policy.variance import VarianceTable

FEATURE_DIM = 10  # position(3) + rotation 6D(6) + gripper(1)
POSE_FEATURE_DIM = 9


@dataclasses.dataclass(frozen=True)
class StreamConfig:
    """What a stream is. Changing any field changes the trained model (and its cache key).

    Attributes:
        horizon: T_p, predicted chunk length.
        net: the velocity network.
        prior: the flow prior, with world-unit scales.
        logvar_dims: 6 (per dimension) or 2 (position, rotation).
        condition: condition on the current EE pose in the frame (off: the paper's
            "w/o conditioning" ablation).
        context: frames whose poses join the condition (the global-frame baseline).
        frame_rule: how frame poses are read (skill_start | every_chunk).
    """

    horizon: int = HORIZON
    net: NetConfig = NetConfig()
    prior: PriorConfig = PriorConfig()
    logvar_dims: int = 6
    condition: bool = True
    context: tuple[str, ...] = ()
    frame_rule: str = "skill_start"

    def __post_init__(self) -> None:
        if self.logvar_dims not in (2, 6):
            raise ValueError(f"logvar_dims must be 6 or 2, got {self.logvar_dims}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StreamConfig:
        d = dict(d)
        d["net"] = NetConfig(**{**d["net"], "down_dims": tuple(d["net"]["down_dims"])})
        d["prior"] = PriorConfig(**d["prior"])
        d["context"] = tuple(d["context"])
        return cls(**d)


def rot6d(quat: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz -> (..., 6): the first two rotation-matrix columns (continuous, sign-free)."""
    m = g.quat_to_matrix(quat)
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def _flow_times(t, z: torch.Tensor) -> torch.Tensor:
    """A flow time for each of z's B rows: a scalar (number or 0-d tensor) becomes (B,)
    float32 on z's device; a (B,) tensor is kept as it is, moved to z's device."""
    t = torch.as_tensor(t, device=z.device)
    return t.to(torch.float32).expand(z.shape[0]) if t.ndim == 0 else t


# With EVAL_ROWS set, the networks run out of training over blocks of exactly that many
# rows, the last block padded with copies of its first row (None, the default: the rows as
# they come). oneDNN and MKL pick their kernels by the number of rows, so in float32 a
# row's output changes by about 1e-7 with the rows beside it; over blocks of one size it is
# the same whatever the batch, and float32 episodes then pass tests/test_batched_eval.py
# (measured with EVAL_ROWS = 32 and float32 evaluation). It is off because on this CPU
# float32 does not pay at the policy level (benchmarks/eval_dtype.py: 0.9-1.2x of float64
# unblocked, 0.65-1.0x blocked, at 8 and 30 rows); it is the batch-invariant float32 path
# for a device where float32 is the fast type.
EVAL_ROWS: int | None = None


def _in_blocks(net: nn.Module, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, rows: int | None):
    if rows is None:
        return net(x, t, cond)
    n, out = x.shape[0], []
    for start in range(0, n, rows):
        parts = [x[start:start + rows], t[start:start + rows], cond[start:start + rows]]
        pad = rows - parts[0].shape[0]
        if pad:
            parts = [torch.cat([p, p[:1].expand(pad, *p.shape[1:])]) for p in parts]
        out.append(net(*parts)[:rows - pad])
    return torch.cat(out)


@dataclasses.dataclass
class StreamOutput:
    """velocity: (B, T, 7) model units; progress: (B, T); logvar: (B, T, L) model units."""

    velocity: torch.Tensor
    progress: torch.Tensor
    logvar: torch.Tensor


class StreamModel(nn.Module):
    """A trained (or training) stream.

    Attributes:
        cfg: its StreamConfig. frame: frame name. skill: skill index. task: task name.
        norm: position normaliser of the frame dataset.
        variance: the demo-derived logvar table (world units), for supervision and reports.
        mixture: demo frame poses for the mixture prior (None otherwise).
    """

    def __init__(self, cfg: StreamConfig, *, frame: str, skill: int, task: str, norm: Normalizer,
                 variance: VarianceTable, mixture: MixtureData | None = None):
        super().__init__()
        self.cfg, self.frame, self.skill, self.task = cfg, frame, skill, task
        self.norm, self.variance, self.mixture = norm, variance, mixture
        cond_dim = (FEATURE_DIM if cfg.condition else 0) + POSE_FEATURE_DIM * len(cfg.context)
        self.net = build_network(cfg.net, FEATURE_DIM, 7, cond_dim, cfg.horizon)
        # Progress and logvar get their own small MLP: they share no capacity with the
        # velocity, and read the (noisy) chunk itself, so they work without conditioning too.
        self.heads = build_network(NetConfig(kind="mlp", hidden=256, layers=2), FEATURE_DIM,
                                   1 + cfg.logvar_dims, cond_dim, cfg.horizon)

    @property
    def name(self) -> str:
        return f"{self.task}/skill{self.skill}/{self.frame}"

    # ------------------------------------------------------------ features
    def state_features(self, z: torch.Tensor) -> torch.Tensor:
        """(B, T, 8) model-unit state -> (B, T, 10) network input."""
        pos, quat, grip = split(z)
        return torch.cat([pos, rot6d(quat), grip], dim=-1)

    def condition(self, ee_local: torch.Tensor, grip_now: torch.Tensor,
                  context: torch.Tensor | None = None) -> torch.Tensor:
        """Condition vector (B, D) from the EE pose in the frame (B, 7) metres, the gripper (B,),
        and context frame poses in the frame (B, C, 7)."""
        parts = []
        if self.cfg.condition:
            pos = self.norm.to_model("position", ee_local[:, :3])
            parts.append(torch.cat([pos, rot6d(ee_local[:, 3:]), grip_now[:, None].to(pos.dtype)], -1))
        if self.cfg.context:
            if context is None or context.shape[1] != len(self.cfg.context):
                raise ValueError(f"stream {self.name} needs context poses for {self.cfg.context}")
            pos = self.norm.to_model("position", context[..., :3])
            parts.append(torch.cat([pos, rot6d(context[..., 3:])], -1).flatten(1))
        if not parts:
            return ee_local.new_zeros(ee_local.shape[0], 0)
        return torch.cat(parts, -1)

    # ------------------------------------------------------------ model
    def forward(self, z: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> StreamOutput:
        """z: (B, T, 8) model units; t: (B,) or scalar flow time; cond: (B, D)."""
        t = _flow_times(t, z)
        dt = next(self.net.parameters()).dtype
        feats, t, cond = self.state_features(z).to(dt), t.to(dt), cond.to(dt)
        rows = None if self.training else EVAL_ROWS
        out = _in_blocks(self.net, feats, t, cond, rows).to(z.dtype)
        heads = _in_blocks(self.heads, feats, t, cond, rows).to(z.dtype)
        # The net predicts the angular velocity in the stream's frame; rotating it into the
        # body frame of z here spares the net from learning that rotation itself.
        omega = g.quat_rotate(g.quat_conj(z[..., 3:7]), out[..., 3:6])
        velocity = torch.cat([out[..., :3], omega, out[..., 6:7]], dim=-1)
        return StreamOutput(velocity=velocity, progress=torch.sigmoid(heads[..., 0]), logvar=heads[..., 1:])

    def forward_heads(self, z: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``forward``'s progress (B, T) and logvar (B, T, L) alone, without the velocity
        network: composers read only these at t = 1. Arguments as ``forward``."""
        t = _flow_times(t, z)
        dt = next(self.net.parameters()).dtype
        heads = _in_blocks(self.heads, self.state_features(z).to(dt), t.to(dt), cond.to(dt),
                           None if self.training else EVAL_ROWS).to(z.dtype)
        return torch.sigmoid(heads[..., 0]), heads[..., 1:]

    def prior_sample(self, ee_local: torch.Tensor, grip_now: torch.Tensor,
                     generator: rng.Generator = None) -> torch.Tensor:
        """z0 (B, T, 8) in model units from this stream's own prior."""
        return sample_prior(self.cfg.prior, self.norm, ee_local, grip_now, self.cfg.horizon,
                            generator=generator, mixture=self.mixture)

    @torch.no_grad()
    def sample(self, ee_local: torch.Tensor, grip_now: torch.Tensor, *, steps: int,
               context: torch.Tensor | None = None, z0: torch.Tensor | None = None,
               generator: rng.Generator = None) -> tuple[torch.Tensor, StreamOutput]:
        """Integrate the flow from z0 (its own prior by default).

        Returns:
            z1 (B, T, 8) in model units, and the heads evaluated at (z1, t=1).
        """
        cond = self.condition(ee_local, grip_now, context)
        if z0 is None:
            z0 = self.prior_sample(ee_local, grip_now, generator)
        z1 = integrate(lambda z, t: self(z, t, cond).velocity, z0, steps=steps)
        return z1, self(z1, torch.ones((), device=z1.device), cond)

    # ------------------------------------------------------------ units
    def to_local_poses(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Model-unit state (B, T, 8) -> local poses (B, T, 7) metres and gripper (B, T)."""
        pos, quat, grip = split(z)
        return torch.cat([self.norm.to_world("position", pos), quat], -1), grip[..., 0]

    def from_local_poses(self, poses: torch.Tensor, gripper: torch.Tensor) -> torch.Tensor:
        """Local poses (B, T, 7) metres and gripper (B, T) -> model-unit state (B, T, 8)."""
        return join(self.norm.to_model("position", poses[..., :3]), poses[..., 3:], gripper[..., None])
