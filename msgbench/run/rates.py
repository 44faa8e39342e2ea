"""Rates measured on this machine, kept in the cache, and the cost estimate built on them.

Every run refreshes ``$MSGBENCH_CACHE/rates.json`` from what its stages measured:

- per task: env steps per second (single env, inside the rollout loop), env steps per
  episode, and seconds per recorded demo;
- per policy cost class (:func:`policy_class`: composer, particles, corrector and ODE
  steps, network width; the weighting does not change the cost): seconds per policy call
  and per batch row, at the batch sizes seen;
- per training class (:func:`train_class`: network width, horizon, batch): seconds per
  training step.

``msgbench validate`` adds up the work left of a suite from these rates and names every
rate it would need that has not been measured yet, instead of guessing it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from msgbench.atomic import write_file
from msgbench.cache import cache_root
from msgbench.compose.config import COMPOSER_RULES
from msgbench.run.stages import batch_size

RATES_FILE = "rates.json"
KEEP = 0.5  # weight of a new measurement against the stored rate (an exponential mean)


def rates_path(cache: Path | None = None) -> Path:
    return Path(cache or cache_root()) / RATES_FILE


def load_rates(cache: Path | None = None) -> dict[str, Any]:
    """The stored rates (empty where nothing was measured; a damaged file counts as empty)."""
    path = rates_path(cache)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _save(rates: dict[str, Any], cache: Path | None) -> None:
    write_file(json.dumps(rates, indent=1, sort_keys=True).encode(), rates_path(cache))


def _mix(table: dict, key: str, value: float) -> None:
    old = table.get(key)
    table[key] = value if old is None else KEEP * value + (1 - KEEP) * old


def policy_class(method, model) -> str:
    """What a policy call's cost depends on (not the weighting, not the label)."""
    dims = "x".join(map(str, model.down_dims))
    if not method.is_msg:
        return f"single ode{method.resolved_steps} net{dims}"
    composer = COMPOSER_RULES[method.composer].cost_name(method.mcmc_steps)
    return f"{composer} K{method.compose_config().particles} ode{method.resolved_steps} net{dims}"


def train_class(cfg, train) -> str:
    dims = "x".join(map(str, cfg.net.down_dims))
    return f"net{dims} h{cfg.horizon} batch{train.batch}"


# ---------------------------------------------------------------- refresh (the driver calls these)
def update_eval_rates(cell, result: dict[str, Any], model, cache: Path | None = None) -> None:
    """A finished cell's env and policy timing."""
    timing = result.get("timing") or {}
    if not timing.get("env_steps") or not timing.get("calls"):
        return
    rates = load_rates(cache)
    task = cell.task.name
    _mix(rates.setdefault("env_steps_per_s", {}), task, timing["env_steps"] / max(timing["env"], 1e-9))
    _mix(rates.setdefault("steps_per_episode", {}), task, timing["env_steps"] / max(len(result["episodes"]), 1))
    per_call = rates.setdefault("policy", {}).setdefault(policy_class(cell.method, model), {})
    batch = str(round(timing["rows"] / timing["calls"]))
    _mix(per_call, batch, timing["policy"] / timing["calls"])
    _save(rates, cache)


def update_train_rate(job, info: dict[str, Any], cache: Path | None = None) -> None:
    if not info.get("steps"):
        return
    rates = load_rates(cache)
    _mix(rates.setdefault("train_step_s", {}), train_class(job.cfg, job.train), info["seconds"] / info["steps"])
    _save(rates, cache)


def update_demo_rate(job, seconds: float, cache: Path | None = None) -> None:
    rates = load_rates(cache)
    _mix(rates.setdefault("demo_s", {}), job.task.name, seconds / max(job.n, 1))
    _save(rates, cache)


# ---------------------------------------------------------------- the estimate
def call_seconds(table: dict[str, float], batch: int) -> float:
    """Seconds of one call at ``batch`` rows: the per-row cost at the measured batch size
    nearest it (on a log scale) times the rows."""
    nearest = min(table, key=lambda b: abs(math.log(int(b)) - math.log(batch)))
    return table[nearest] / int(nearest) * batch


def estimate(plan, cells, demo_jobs, stream_jobs, rates: dict[str, Any], *, workers: int) -> dict[str, Any]:
    """Seconds of the work left, by stage, on ``workers`` workers, and the rates missing.

    cells: the cells still to run; demo_jobs and stream_jobs: those still to record and train.
    Demo recording and training run in parallel over the workers; evaluation too, one cell
    per worker. The wall time is the sum of the stages' work over the workers: a lower
    bound where a stage has fewer jobs than workers.
    """
    missing: set[str] = set()
    demo = 0.0
    for job in demo_jobs:
        rate = rates.get("demo_s", {}).get(job.task.name)
        if rate is None:
            missing.add(f"demo recording seconds for {job.task.name}")
        else:
            demo += rate * job.n
    train = 0.0
    for job in stream_jobs:
        rate = rates.get("train_step_s", {}).get(train_class(job.cfg, job.train))
        if job.epochs is not None:
            missing.add("training steps of epoch budgets (known once their demos are recorded)")
        elif rate is None:
            missing.add(f"training seconds per step for {train_class(job.cfg, job.train)}")
        else:
            train += rate * job.train.steps
    evaluation = 0.0
    for cell in cells:
        task = cell.task.name
        env_rate = rates.get("env_steps_per_s", {}).get(task)
        steps = rates.get("steps_per_episode", {}).get(task)
        table = rates.get("policy", {}).get(policy_class(cell.method, plan.suite.model))
        if env_rate is None:
            missing.add(f"env steps/s for {task}")
        if steps is None:
            missing.add(f"steps per episode for {task}")
        if table is None:
            missing.add(f"policy seconds per call for '{policy_class(cell.method, plan.suite.model)}'")
        if env_rate is None or steps is None or table is None:
            continue
        episodes = len(cell.eval_seeds)
        batch = batch_size(cell.eval.batch, episodes, camera=cell.method.frame_source != "sim")
        calls = math.ceil(steps / cell.eval.exec_horizon)
        batches = math.ceil(episodes / batch)
        evaluation += episodes * steps / env_rate + batches * calls * call_seconds(table, batch)
    w = max(1, workers)
    stages = dict(demos=demo / w, training=train / w, evaluation=evaluation / w)
    return dict(seconds=sum(stages.values()), stages=stages, workers=w, missing=sorted(missing))


def describe(est: dict[str, Any]) -> list[str]:
    """The estimate as lines for the terminal."""
    hours = lambda s: f"{s / 3600:.1f} h" if s >= 3600 else f"{s / 60:.0f} min"  # noqa: E731
    parts = ", ".join(f"{k} {hours(v)}" for k, v in est["stages"].items() if v > 0)
    lines = [f"  estimate on this machine: {hours(est['seconds'])} with {est['workers']} workers"
             + (f" ({parts})" if parts else "")]
    if est["missing"]:
        lines.append("  not measured yet (left out of the estimate; a run measures them):")
        lines += [f"    - {m}" for m in est["missing"]]
    return lines
