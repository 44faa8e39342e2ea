"""Training one stream: Riemannian flow matching + progress and logvar heads.

AdamW, a cosine learning rate with warm-up, an EMA of the weights (the EMA is what is
saved and sampled), and a fixed seed: the same data and config give the same weights
on the same machine.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from msgbench.atomic import atomic_file
from msgbench.data.dataset import StreamSamples
from msgbench.geometry import to_world
from msgbench.policy import rng
from msgbench.policy.chunk_error import held_out_error
from msgbench.policy.flow import geodesic, target_velocity
from msgbench.policy.priors import MixtureData
from msgbench.policy.stream import StreamConfig, StreamModel
from msgbench.policy.units import Normalizer
from msgbench.policy.variance import grouped, variance_table

SCHEDULES = ("cosine", "constant")
EARLY_STOP_PATIENCE = 500  # steps; benchmarks/early_stop.py on four tasks (docs/tuning.md); off by default
EARLY_STOP_MIN_DELTA = 0.01  # the same measurement; 0.02 at patience 200 lost success
RESUME_EVERY_S = 60.0  # a run cut short loses at most this much of a stream's training

log = logging.getLogger(__name__)


class TrainingError(RuntimeError):
    """Training cannot go on (a NaN or inf loss, bad data)."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """steps: optimiser steps (with ``patience``, the most); batch: samples per step; ema:
    EMA decay of the weights; schedule: the learning rate after warm-up, "cosine" (to 0
    at ``steps``) or "constant"; patience: stop once the held-out chunk error, checked
    every ``check_every`` steps, has not improved on the best by the fraction ``min_delta``
    for this many steps, and keep the best checked weights (None: train every step)."""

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
    patience: int | None = None
    check_every: int = 100
    min_delta: float = 0.0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch < 1:
            raise ValueError(f"steps and batch must be >= 1, got {self.steps}, {self.batch}")
        if not 0 <= self.ema < 1:
            raise ValueError(f"ema must be in [0, 1), got {self.ema}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {', '.join(SCHEDULES)}, got {self.schedule!r}")
        if self.patience is not None and (self.patience < 1 or self.check_every < 1):
            raise ValueError(f"patience and check_every must be >= 1, got {self.patience}, {self.check_every}")
        if not 0 <= self.min_delta < 1:
            raise ValueError(f"min_delta must be in [0, 1), got {self.min_delta}")

    def to_dict(self) -> dict[str, Any]:
        """The options as keys hold them: the early-stop ones only when it is on, so the
        keys of full-budget streams stay as they were before early stopping existed."""
        out = dataclasses.asdict(self)
        if self.patience is None:
            del out["patience"], out["check_every"], out["min_delta"]
        return out


@dataclasses.dataclass(frozen=True)
class FitRecord:
    """What one training did: the steps it ran, and with held-out samples the step of the
    best check and its held-out error (``chunk_error.held_out_error``); ``resumed_at``: the
    step its saved state resumed from (0: trained from the start)."""

    steps: int
    best_step: int | None = None
    held_out_error: float | None = None
    resumed_at: int = 0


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
                 skill: int, task: str, progress: Callable[[int, float], None] | None = None,
                 held_out: StreamSamples | None = None,
                 on_check: Callable[[int, float, StreamModel], None] | None = None,
                 resume: Path | None = None, resume_every_s: float | None = None) -> StreamModel:
    """Train one stream on its local-frame samples; returns the EMA model in eval mode, with
    its ``FitRecord`` as ``fit_record``.

    With ``held_out`` (samples of demos it does not train on), the EMA's held-out chunk
    error is checked every ``train.check_every`` steps and at the last, and passed to
    ``on_check(step, error, ema)``. The checks draw from their own generator, so the
    weights are those of training without them. With ``train.patience`` the training
    stops at the first check ``patience`` steps past the best one, and returns the best.

    With ``resume`` (a file for this stream's options alone), the training state (weights,
    EMA, optimiser, generators, the best check) is saved there every ``resume_every_s``
    seconds (default ``RESUME_EVERY_S``), and a training that finds the file goes on from it: the weights are those of
    one uninterrupted training, bit for bit. The caller removes the file once the stream
    is saved; an unreadable one is set aside with a warning and training starts over.

    Raises:
        TrainingError: NaN/inf in the data, or a non-finite loss (naming the stream and step).
        ValueError: ``train.patience`` without ``held_out``.
    """
    if train.patience is not None and held_out is None:
        raise ValueError(f"stream {task}/skill{skill}/{frame}: early stopping (patience) needs held-out samples")
    if held_out is not None:
        _check_finite(held_out, f"{task}/skill{skill}/{frame} (held out)")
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
    best = _Best()
    start = _resume(resume, train.steps, model, ema, opt, gen, best) if resume is not None else 0
    every_s = RESUME_EVERY_S if resume_every_s is None else resume_every_s
    saved_at = time.monotonic()
    step = start - 1
    for step in range(start, train.steps):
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
        stop = False
        if held_out is not None and ((step + 1) % train.check_every == 0 or step + 1 == train.steps):
            if best.check(step + 1, ema, held_out, on_check, train.min_delta, keep=train.patience is not None):
                stop = train.patience is not None and step + 1 - best.step >= train.patience
        if resume is not None and not stop and step + 1 < train.steps and time.monotonic() - saved_at >= every_s:
            _save_state(resume, step + 1, model, ema, opt, gen, best)
            saved_at = time.monotonic()
        if progress is not None:
            progress(step + 1, float(loss.detach()))
        if stop:
            break
    if train.patience is not None:
        ema.load_state_dict(best.state)
    ema.fit_record = FitRecord(steps=step + 1, best_step=best.step if held_out is not None else None,
                               held_out_error=best.error if held_out is not None else None, resumed_at=start)
    return ema.eval()


def _save_state(path: Path, step: int, model, ema, opt, gen: torch.Generator, best: _Best) -> None:
    """The training state after ``step`` steps, written atomically (a reader never sees half a file)."""
    state = dict(step=step, model=model.state_dict(), ema=ema.state_dict(), opt=opt.state_dict(),
                 gen=gen.get_state(), torch_rng=torch.get_rng_state(),
                 best=dict(step=best.step, error=best.error, state=best.state))
    with atomic_file(path) as tmp:
        torch.save(state, tmp)


def _resume(path: Path, steps: int, model, ema, opt, gen: torch.Generator, best: _Best) -> int:
    """Load the state saved at ``path`` into the training's objects; the step to go on from
    (0 without a file, or with one that cannot be read, which is renamed ``*.bad``)."""
    if not path.exists():
        return 0
    try:
        state = torch.load(path, weights_only=True)
        if not 0 < int(state["step"]) < steps or not {"model", "ema", "opt", "gen", "torch_rng", "best"} <= set(state):
            raise ValueError(f"step {state['step']} of {steps}, or parts missing")
    except Exception as e:  # a damaged file: start over rather than fail the stream
        log.warning("training state %s cannot be resumed (%s); training from the start", path, e)
        path.replace(path.with_name(path.name + ".bad"))
        return 0
    model.load_state_dict(state["model"])
    ema.load_state_dict(state["ema"])
    opt.load_state_dict(state["opt"])
    gen.set_state(state["gen"])
    torch.set_rng_state(state["torch_rng"])
    best.step, best.error, best.state = state["best"]["step"], state["best"]["error"], state["best"]["state"]
    return int(state["step"])


class _Best:
    """The best held-out check so far (its step, error and, when kept, the EMA's weights)."""

    def __init__(self) -> None:
        self.step, self.error, self.state = 0, math.inf, None

    def check(self, step: int, ema: StreamModel, held_out: StreamSamples, on_check, min_delta: float,
              keep: bool) -> bool:
        """Check the EMA at ``step``; True when it did not improve on the best by ``min_delta``."""
        error = held_out_error(ema, held_out)  # no dropout or batch norm: the mode does not matter
        if on_check is not None:
            on_check(step, error, ema)
        if error < self.error * (1 - min_delta):
            self.step, self.error = step, error
            if keep:
                self.state = copy.deepcopy(ema.state_dict())
            return False
        return True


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
