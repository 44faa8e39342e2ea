"""Training one stream: Riemannian flow matching + progress and logvar heads.

AdamW, a cosine learning rate with warm-up, an EMA of the weights (the EMA is what is
saved and sampled), and a fixed seed: the same data and config give the same weights
on the same machine.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from typing import Any

import torch

from msgbench.data.dataset import StreamSamples
from msgbench.geometry import to_world
from msgbench.policy import rng
from msgbench.policy.flow import geodesic, target_velocity
from msgbench.policy.priors import MixtureData
from msgbench.policy.stream import StreamConfig, StreamModel
from msgbench.policy.units import Normalizer
from msgbench.policy.variance import grouped, variance_table

SCHEDULES = ("cosine", "constant")


class TrainingError(RuntimeError):
    """Training cannot go on (a NaN or inf loss, bad data)."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """steps: optimiser steps; batch: samples per step; ema: EMA decay of the weights;
    schedule: the learning rate after warm-up, "cosine" (to 0 at ``steps``) or "constant"."""

    steps: int = 2000  # chosen by benchmarks/learning_curve.py (docs/tuning.md, "Training budget")
    batch: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-6
    warmup: int = 50
    ema: float = 0.99
    seed: int = 0
    progress_weight: float = 1.0
    logvar_weight: float = 0.1
    rotation_weight: float = 10.0
    schedule: str = "cosine"

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch < 1:
            raise ValueError(f"steps and batch must be >= 1, got {self.steps}, {self.batch}")
        if not 0 <= self.ema < 1:
            raise ValueError(f"ema must be in [0, 1), got {self.ema}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {', '.join(SCHEDULES)}, got {self.schedule!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _lr_factor(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup:
        return (step + 1) / cfg.warmup
    if cfg.schedule == "constant":
        return 1.0
    frac = (step - cfg.warmup) / max(cfg.steps - cfg.warmup, 1)
    return 0.5 * (1 + math.cos(math.pi * min(frac, 1.0)))


def _check_finite(samples: StreamSamples, name: str) -> None:
    for field in ("obs", "chunk", "gripper", "progress", "gripper_now", "frame", "context"):
        value = getattr(samples, field)
        if not torch.isfinite(value).all():
            raise TrainingError(f"stream {name}: training data field {field!r} holds NaN or inf")


def build_stream(samples: StreamSamples, cfg: StreamConfig, *, frame: str, skill: int,
                 task: str) -> StreamModel:
    """An untrained stream whose statistics (normaliser, logvar table, mixture) come from samples."""
    name = f"{task}/skill{skill}/{frame}"
    _check_finite(samples, name)
    norm = Normalizer.fit(torch.cat([samples.chunk[..., :3].reshape(-1, 3), samples.obs[:, :3]]))
    table = variance_table(samples.chunk[:, 0], samples.progress[:, 0], samples.demo)
    mixture = None
    if cfg.prior.kind == "mixture":
        # a world Gaussian where the demos' EE was, mapped through the demos' frame poses
        ee_world = to_world(samples.obs, samples.frame)
        spread = float((ee_world[:, :3] - ee_world[:, :3].mean(0)).square().sum(-1).mean().sqrt())
        center = torch.cat([ee_world[:, :3].mean(0), ee_world[0, 3:]])
        mixture = MixtureData(frames=samples.frame.unique(dim=0), center=center, pos_std=max(spread, 1e-3))
    return StreamModel(cfg, frame=frame, skill=skill, task=task, norm=norm, variance=table, mixture=mixture)


def train_stream(samples: StreamSamples, cfg: StreamConfig, train: TrainConfig, *, frame: str,
                 skill: int, task: str, progress: Callable[[int, float], None] | None = None) -> StreamModel:
    """Train one stream on its local-frame samples; returns the EMA model in eval mode.

    Raises:
        TrainingError: NaN/inf in the data, or a non-finite loss (naming the stream and step).
    """
    torch.manual_seed(train.seed)
    gen = torch.Generator().manual_seed(train.seed)
    model = build_stream(samples, cfg, frame=frame, skill=skill, task=task)
    ema = copy.deepcopy(model).requires_grad_(False)
    opt = torch.optim.AdamW(model.parameters(), lr=train.lr, weight_decay=train.weight_decay)

    x1 = model.from_local_poses(samples.chunk, samples.gripper)  # (M, T, 8) model units
    cond_all = model.condition(samples.obs, samples.gripper_now, samples.context)
    lv = model.variance.lookup(samples.progress)  # (M, T, 6) world units
    if cfg.logvar_dims == 2:
        lv = grouped(lv)
    lv_target = model.norm.to_model("logvar", lv, linear=slice(0, 3 if cfg.logvar_dims == 6 else 1))
    M = len(samples)
    vel_weight = torch.tensor([1.0] * 3 + [train.rotation_weight] * 3 + [1.0], dtype=x1.dtype, device=x1.device)
    for step in range(train.steps):
        # the draws are the CPU generator's (the same weights on every device), then moved
        idx = rng.randint(M, (train.batch,), generator=gen, device=x1.device)
        z0 = model.prior_sample(samples.obs[idx], samples.gripper_now[idx], generator=gen)
        t = torch.rand(len(idx), generator=gen, dtype=torch.float64).to(x1.device)  # cpu: the seeded CPU generator
        zt = geodesic(z0, x1[idx], t)
        out = model(zt, t, cond_all[idx])
        fm = ((out.velocity - target_velocity(z0, x1[idx])).square() * vel_weight).sum(-1).mean()
        prog = (out.progress - samples.progress[idx]).square().mean()
        logv = (out.logvar - lv_target[idx]).square().mean()
        loss = fm + train.progress_weight * prog + train.logvar_weight * logv
        if not torch.isfinite(loss):
            raise TrainingError(f"stream {model.name}: loss is {float(loss)} at step {step}")
        for group in opt.param_groups:
            group["lr"] = train.lr * _lr_factor(step, train)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            for pe, pm in zip(ema.parameters(), model.parameters()):
                pe.lerp_(pm, 1 - train.ema)
            for be, bm in zip(ema.buffers(), model.buffers()):
                be.copy_(bm)
        if progress is not None:
            progress(step + 1, float(loss.detach()))
    return ema.eval()


@torch.no_grad()
def flow_loss(model: StreamModel, samples: StreamSamples, *, seed: int = 0, repeats: int = 4) -> float:
    """Mean flow-matching loss of a model on samples, with fixed noise (for comparisons)."""
    gen = torch.Generator().manual_seed(seed)
    x1 = model.from_local_poses(samples.chunk, samples.gripper)
    cond = model.condition(samples.obs, samples.gripper_now, samples.context)
    total = 0.0
    for _ in range(repeats):
        z0 = model.prior_sample(samples.obs, samples.gripper_now, generator=gen)
        t = torch.rand(len(samples), generator=gen, dtype=torch.float64).to(x1.device)  # cpu: the seeded CPU generator
        out = model(geodesic(z0, x1, t), t, cond)
        total += float((out.velocity - target_velocity(z0, x1)).square().sum(-1).mean())
    return total / repeats
