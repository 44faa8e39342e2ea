"""The floor of each stage's time on this machine, and the bare rates it is built from.

A stage's floor is the time its unavoidable work takes at the bare rate of one core of
this machine, with nothing of the loop around it:

- **training**: the FLOPs of one training step of the stream's network (one forward and
  backward of the real :class:`~msgbench.policy.stream.StreamModel`, counted by
  ``torch.utils.flop_counter.FlopCounterMode``) times the steps, over the GFLOP/s that a
  bare forward and backward of that network reaches on one core (no optimiser, no EMA,
  no prior draws, inputs made once): ``train_gflops_per_s`` per training class in
  ``rates.json``;
- **evaluation**: episodes x env steps per episode over the raw env's steps/s (a plain
  ManiSkill env of the task, stepped with one constant action, one env on one core):
  ``raw_env_steps_per_s`` per task;
- **demos**: the recorded demos' env steps (``demo_skill_steps``: steps per skill of one
  kept demo) over the same raw env rate.

The bare rates are timed in CPU seconds of this process (``time.process_time``) with one
torch thread: the work of one core, which other work sharing the machine does not
stretch (on a loaded machine wall seconds were up to 4x the CPU seconds). The estimate's
rates are wall seconds, as a run measures them, so a stage's ratio (estimate over floor)
holds the loop's overhead and whatever sharing the cores cost when its rates were
measured. Each worker counts one core, so a floor divides over the workers as the
estimate does.

``msgbench validate`` prints each stage's estimate beside its floor and the ratio of the
two (``run.rates.estimate``); ``benchmarks/floor.py`` measures the bare rates, and so
does ``validate --measure`` where they are missing.
"""

from __future__ import annotations

import contextlib
import functools
import math
import time

import torch

from msgbench.policy.stream import FEATURE_DIM, POSE_FEATURE_DIM, StreamConfig, StreamModel
from msgbench.policy.units import Normalizer
from msgbench.policy.variance import VarianceTable


def stream_model(cfg: StreamConfig) -> StreamModel:
    """An untrained stream of ``cfg`` with unit statistics: the network a training step runs."""
    return StreamModel(cfg, frame="floor", skill=0, task="floor", norm=Normalizer((0.0, 0.0, 0.0), 1.0),
                       variance=VarianceTable(torch.zeros(4, 6)))


def cond_dim(cfg: StreamConfig) -> int:
    return (FEATURE_DIM if cfg.condition else 0) + POSE_FEATURE_DIM * len(cfg.context)


def step_inputs(cfg: StreamConfig, batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(z (B, T, 8) with unit quaternions, t (B,) float64, cond (B, D)) as a training step feeds them."""
    gen = torch.Generator().manual_seed(seed)
    z = torch.randn(batch, cfg.horizon, 8, generator=gen, dtype=torch.float64)
    z[..., 3:7] = torch.nn.functional.normalize(z[..., 3:7], dim=-1)
    t = torch.rand(batch, generator=gen, dtype=torch.float64)
    return z, t, torch.randn(batch, cond_dim(cfg), generator=gen, dtype=torch.float64)


def _forward_backward(model: StreamModel, z, t, cond) -> None:
    """One forward and backward, with a loss of the three outputs (as training has)."""
    model.zero_grad(set_to_none=True)
    out = model(z, t, cond)
    (out.velocity.square().mean() + out.progress.square().mean() + out.logvar.square().mean()).backward()


def _flop_key(cfg: StreamConfig) -> tuple:
    """What a step's FLOPs depend on (not the prior, the frame rule or the context's names)."""
    return cfg.net, cfg.horizon, cfg.condition, len(cfg.context), cfg.logvar_dims


@functools.lru_cache(maxsize=64)
def _flops(key: tuple, batch: int) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    net, horizon, condition, context, logvar_dims = key
    cfg = StreamConfig(horizon=horizon, net=net, condition=condition, context=tuple(f"c{i}" for i in range(context)),
                       logvar_dims=logvar_dims)
    model = stream_model(cfg)
    z, t, cond = step_inputs(cfg, batch)
    with FlopCounterMode(display=False) as counter:
        _forward_backward(model, z, t, cond)
    return float(counter.get_total_flops())


def train_step_flops(cfg: StreamConfig, batch: int) -> float:
    """FLOPs of one training step's forward and backward of the stream network of ``cfg``
    at ``batch`` samples (the velocity UNet and the heads' MLP; the matrix products and
    convolutions, which is what FlopCounterMode counts)."""
    return _flops(_flop_key(cfg), int(batch))


@contextlib.contextmanager
def one_thread():
    """Torch on one thread for the block (the bare rates are one core's)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def bare_step_seconds(cfg: StreamConfig, batch: int, steps: int = 10, warmup: int = 1, repeats: int = 1) -> float:
    """CPU seconds of one bare forward and backward of the network on one torch thread:
    the best of ``repeats`` means over ``steps`` steps, after ``warmup`` steps."""
    model = stream_model(cfg)
    z, t, cond = step_inputs(cfg, batch)
    best = math.inf
    with one_thread():
        for _ in range(warmup):
            _forward_backward(model, z, t, cond)
        for _ in range(repeats):
            t0 = time.process_time()
            for _ in range(steps):
                _forward_backward(model, z, t, cond)
            best = min(best, (time.process_time() - t0) / steps)
    return best


def bare_step_gflops(cfg: StreamConfig, batch: int, steps: int = 10, warmup: int = 1, repeats: int = 1) -> float:
    """GFLOP/s of the bare forward and backward (:func:`bare_step_seconds`)."""
    return train_step_flops(cfg, batch) / bare_step_seconds(cfg, batch, steps, warmup, repeats) / 1e9


def _busy(cfg: StreamConfig, batch: int, ready, stop) -> None:
    model = stream_model(cfg)
    z, t, cond = step_inputs(cfg, batch)
    torch.set_num_threads(1)
    _forward_backward(model, z, t, cond)
    ready.release()
    while not stop.is_set():
        _forward_backward(model, z, t, cond)


@contextlib.contextmanager
def busy_neighbours(n: int, cfg: StreamConfig | None = None, batch: int = 128, start_timeout_s: float = 120.0):
    """``n`` processes running bare training steps (one torch thread each) for the block:
    a run's other workers, busy, beside the one whose rates are measured. The cores of a
    machine slow each other (docs/evaluation.md, floors), so a rate measured alone would
    be faster than the same job in a run with every worker busy."""
    if n <= 0:
        yield
        return
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # a fresh interpreter: no state of this one (Ray, envs) is copied
    ready, stop = ctx.Semaphore(0), ctx.Event()
    procs = [ctx.Process(target=_busy, args=(cfg or StreamConfig(), batch, ready, stop), daemon=True)
             for _ in range(n)]
    for p in procs:
        p.start()
    try:
        for _ in procs:  # each has run its first step: the load is on
            ready.acquire(timeout=start_timeout_s)
        yield
    finally:
        stop.set()
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
                p.join()


def matmul_gflops(n: int = 1024, repeats: int = 10) -> float:
    """GFLOP/s (CPU seconds, one thread) of an (n x n) float32 matrix product: what a core
    reaches on dense work."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    with one_thread():
        a @ b
        t0 = time.process_time()
        for _ in range(repeats):
            a @ b
        return repeats * 2 * n ** 3 / (time.process_time() - t0) / 1e9


# ---------------------------------------------------------------- the raw env
def hold_action(env) -> torch.Tensor:
    """The ``pd_ee_pose`` action that holds the TCP where it is, gripper open."""
    import msgbench.geometry as g
    from msgbench.tasks.env import root_pose, tcp_pose

    action = g.pose_to_ee_action(tcp_pose(env), root_pose(env), gripper=torch.ones(1, dtype=torch.float64))
    return action.to(torch.float32)


def make_raw_env(spec):
    """The plain env of a task, as evaluation makes its single envs (``tasks.env.make_envs``:
    no reward computed where the task does not ask for one)."""
    from msgbench.tasks.env import make_env

    return make_env(spec, **({} if "reward_mode" in spec.env_kwargs else {"reward_mode": "none"}))


def raw_env_steps_per_s(env, steps: int = 50, warmup: int = 5, repeats: int = 1, seed: int = 0) -> float:
    """Steps per CPU second of one plain env (:func:`make_raw_env`), reset with ``seed`` and
    stepped with one constant action (:func:`hold_action`): the best of ``repeats`` runs of
    ``steps`` steps after ``warmup`` steps; where the env ends it is reset (not timed)."""
    env.reset(seed=seed)
    action = hold_action(env)
    best = 0.0
    for r in range(repeats + 1):
        n = warmup if r == 0 else steps
        spent = 0.0
        for _ in range(n):
            t0 = time.process_time()
            _, _, terminated, truncated, _ = env.step(action)
            spent += time.process_time() - t0
            if bool(torch.as_tensor(terminated).any()) or bool(torch.as_tensor(truncated).any()):
                env.reset(seed=seed)
        if r > 0 and n > 0:
            best = max(best, n / max(spent, 1e-9))
    return best
