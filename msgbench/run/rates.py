"""Rates measured on this machine, kept in the cache, and the cost estimate built on them.

Every run refreshes ``$MSGBENCH_CACHE/rates.json`` from what its stages measured:

- per task: env steps per second (single env, inside the rollout loop), env steps per
  episode, an episode's seconds beside its env steps and policy calls (``episode_other_s``:
  resets that rebuild scenes, loading the streams, the loop's records, traces), seconds
  per recorded demo, and a recorded demo's env steps per skill;
- per policy cost class (:func:`policy_class`: composer, particles, corrector and ODE
  steps, network width; the weighting does not change the cost): seconds per policy call
  and per batch row, at the batch sizes seen;
- per training class (:func:`train_class`: network width, horizon, batch): seconds per
  training step.

Beside them, the bare rates of each stage's floor (``run.floor``): the raw env's steps/s
per task and the GFLOP/s of a bare forward and backward per training class, measured by
``benchmarks/floor.py`` or ``msgbench validate --measure``.

``msgbench validate`` adds up the work left of a suite from these rates and names every
rate it would need that has not been measured yet, instead of guessing it: a total that
leaves something out is a lower bound and says so. ``validate --measure`` measures the
missing rates there and then, in a few seconds each; what it measured is marked
provisional (``rates.json``'s ``provisional``: rate -> how it was obtained), and a run's
first measurement of that rate replaces it instead of being averaged with it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from msgbench.atomic import write_file
from msgbench.cache import cache_root
from msgbench.compose.config import COMPOSER_RULES
from msgbench.run.floor import train_step_flops
from msgbench.run.stages import batch_size
from msgbench.suite.plan import task_spec

RATES_FILE = "rates.json"
KEEP = 0.5  # weight of a new measurement against the stored rate (an exponential mean)
PROVISIONAL = "provisional"  # rate path ("table/key[/batch]") -> how a quick measurement got it
UPPER_BOUND = "upper bound"  # a provisional note that starts so: the value is an upper bound
# stage -> the share of their cores' time its jobs got (CPU over wall seconds): rates measured
# on a shared machine are slower than the same jobs on cores of their own
CORE_SHARE = "core_share"
SHARED_BELOW = 0.8  # a share under this is named beside the estimate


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


def rate_name(path: tuple[str, ...]) -> str:
    """A rate's name in ``provisional``: its path in rates.json joined by '/'."""
    return "/".join(path)


def _mix(rates: dict[str, Any], path: tuple[str, ...], value, note: str | None = None) -> None:
    """Store ``value`` at ``path`` (tables, then the key): the exponential mean with the
    stored value, or the value itself where none is stored or the stored one is
    provisional. ``note``: the new value is provisional, obtained so (else it is not).
    A list (steps per skill) is mixed element by element."""
    *tables, key = path
    table = rates
    for name in tables:
        table = table.setdefault(name, {})
    marks = rates.get(PROVISIONAL, {})
    old = table.get(key)
    if old is None or rate_name(path) in marks:
        table[key] = value
    elif isinstance(value, list):
        table[key] = ([KEEP * v + (1 - KEEP) * o for v, o in zip(value, old)]
                      if isinstance(old, list) and len(old) == len(value) else value)
    else:
        table[key] = KEEP * value + (1 - KEEP) * old
    if note is not None:
        rates.setdefault(PROVISIONAL, {})[rate_name(path)] = note
    elif rate_name(path) in marks:
        del marks[rate_name(path)]
        if not marks:
            del rates[PROVISIONAL]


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


def skill_steps(demos, n_skills: int) -> list[float]:
    """Env steps per skill of the mean demo of a demo set (``Demo.skill`` per step)."""
    counts = [0.0] * n_skills
    for demo in demos:
        for k in demo.skill.tolist():
            counts[min(int(k), n_skills - 1)] += 1
    return [c / max(len(demos), 1) for c in counts]


# ---------------------------------------------------------------- refresh (the driver calls these)
def core_share(info: dict[str, Any]) -> float | None:
    """The share of its cores' time a job got: its process's CPU seconds over its wall
    seconds times its torch threads (1.0: the cores were its own; less: other work on the
    machine took the rest). None where the job did not record both."""
    cpu, wall, threads = info.get("cpu_seconds"), info.get("seconds"), info.get("threads")
    if cpu is None or not wall or not threads:
        return None
    return min(1.0, cpu / (wall * threads))


def _mix_share(rates: dict[str, Any], stage: str, info: dict[str, Any]) -> None:
    share = core_share(info)
    if share is not None:
        _mix(rates, (CORE_SHARE, stage), share)


def update_eval_rates(cell, result: dict[str, Any], model, cache: Path | None = None) -> None:
    """A finished cell's env and policy timing."""
    timing = result.get("timing") or {}
    if not timing.get("env_steps") or not timing.get("calls"):
        return
    rates = load_rates(cache)
    _mix_share(rates, "evaluation", result)
    task = cell.task.name
    _mix(rates, ("env_steps_per_s", task), timing["env_steps"] / max(timing["env"], 1e-9))
    _mix(rates, ("steps_per_episode", task), timing["env_steps"] / max(len(result["episodes"]), 1))
    if result.get("seconds") is not None:  # the cell's job beside its env steps and calls, per episode
        other = result["seconds"] - timing["env"] - timing["policy"]
        _mix(rates, ("episode_other_s", task), max(0.0, other) / max(len(result["episodes"]), 1))
    batch = str(round(timing["rows"] / timing["calls"]))
    _mix(rates, ("policy", policy_class(cell.method, model), batch), timing["policy"] / timing["calls"])
    _save(rates, cache)


def update_train_rate(job, info: dict[str, Any], cache: Path | None = None) -> None:
    if not info.get("steps"):
        return
    rates = load_rates(cache)
    run = info["steps"] - info.get("resumed_at", 0)  # the steps this job ran: the seconds are theirs
    if run < 1:
        return
    _mix(rates, ("train_step_s", train_class(job.cfg, job.train)), info["seconds"] / run)
    _mix_share(rates, "training", info)
    if job.train.patience is not None and info.get("budget"):  # where early stopping ends, per task
        _mix(rates, ("train_stop_fraction", job.demos.task.name), info["steps"] / info["budget"])
    _save(rates, cache)


def update_demo_rate(job, seconds: float, cache: Path | None = None) -> None:
    """A recorded demo set's seconds per demo, and (read from the set, where the cache holds
    it) its env steps per skill, for the demos' floor and for epoch budgets' step counts."""
    rates = load_rates(cache)
    _mix(rates, ("demo_s", job.task.name), seconds / max(job.n, 1))
    steps = _recorded_skill_steps(job, cache)
    if steps is not None:
        _mix(rates, ("demo_skill_steps", job.task.name), steps)
    _save(rates, cache)


def _recorded_skill_steps(job, cache: Path | None) -> list[float] | None:
    from msgbench.data.demos import DemoFileError, load_demo_set

    path = getattr(job, "path", None)
    if path is None:
        return None
    try:
        demos = load_demo_set(path(cache)).demos
        return skill_steps(demos, task_spec(job.task).n_skills)
    except (DemoFileError, OSError, ValueError, KeyError):  # a rate is never worth failing a run
        return None


def update_rates(values: dict[tuple[str, ...], Any], cache: Path | None = None,
                 notes: dict[tuple[str, ...], str] | None = None) -> None:
    """Store measured rates, rate path -> value (as the refresh functions store them); those
    in ``notes`` are provisional, obtained as their note says."""
    rates = load_rates(cache)
    for path, value in values.items():
        _mix(rates, path, value, (notes or {}).get(path))
    _save(rates, cache)


# ---------------------------------------------------------------- the estimate
def call_seconds(table: dict[str, float], batch: int) -> float:
    """Seconds of one call at ``batch`` rows: the per-row cost at the measured batch size
    nearest it (on a log scale) times the rows."""
    nearest = min(table, key=lambda b: abs(math.log(int(b)) - math.log(batch)))
    return table[nearest] / int(nearest) * batch


STAGES = ("demos", "training", "evaluation")


class _Stage:
    """One stage's jobs: the estimate and the floor of those that have them, and the sums
    over the jobs that have both (the ratio)."""

    def __init__(self) -> None:
        self.jobs = self.unknown = self.no_floor = 0
        self.seconds = self.floor = self.both_seconds = self.both_floor = 0.0

    def add(self, seconds: float | None, floor: float | None) -> None:
        self.jobs += 1
        self.unknown += seconds is None
        self.no_floor += floor is None
        self.seconds += seconds or 0.0
        self.floor += floor or 0.0
        if seconds is not None and floor is not None:
            self.both_seconds += seconds
            self.both_floor += floor


def epoch_steps(job, rates: dict[str, Any]) -> int | None:
    """An epoch budget's step count from the measured env steps per skill of a demo of its
    task (``demo_skill_steps``) times its demo count: the samples of the stream's skill
    (one per demo action of it), an estimate until the demos exist. None: not measured."""
    steps = rates.get("demo_skill_steps", {}).get(job.demos.task.name)
    if not steps or job.choice.skill >= len(steps):
        return None
    return job.train_config(max(1, round(job.demos.n * steps[job.choice.skill]))).steps


def estimate(plan, cells, demo_jobs, stream_jobs, rates: dict[str, Any], *, workers: int,
             steps: dict[str, int] | None = None) -> dict[str, Any]:
    """Seconds of the work left, by stage, on ``workers`` workers, each stage's floor
    (``run.floor``), and the rates missing.

    cells: the cells still to run; demo_jobs and stream_jobs: those still to record and train;
    steps: stream job id -> step count, for epoch budgets whose demos exist (the others
    take :func:`epoch_steps`). Demo recording and training run in parallel over the
    workers; evaluation too, one cell per worker. The wall time is the sum of the stages'
    work over the workers: a lower bound where a stage has fewer jobs than workers. A
    floor divides over the workers the same way, so a stage's ratio (estimate over
    floor, over the jobs that have both) does not depend on the workers.

    Returns a dict: ``seconds``, ``stages`` (stage -> seconds of the jobs with every rate),
    ``workers``, ``missing`` (the rates not measured, by name), ``lower_bound`` (some job
    is left out), ``left_out`` (what, as phrases: "training of 240 streams"), ``floors``
    (stage -> seconds, None where no job of the stage has its floor rates), ``floor_s``,
    ``ratios`` (stage -> estimate / floor, None where no job has both), ``ratio``,
    ``floor_missing`` (the floor's rates not measured), ``evaluation_parts`` (the
    evaluation's seconds in env steps, in policy calls and in the rest of its episodes) and ``notes`` (parts of the
    estimate that are upper bounds or estimated step counts).
    """
    marks = rates.get(PROVISIONAL, {})
    raw = rates.get("raw_env_steps_per_s", {})
    demo_steps = rates.get("demo_skill_steps", {})
    missing: set[str] = set()
    floor_missing: set[str] = set()
    notes: list[str] = []
    acc = {s: _Stage() for s in STAGES}

    def env_floor(task: str, env_steps: float | None) -> float | None:
        if raw.get(task) is None:
            floor_missing.add(f"raw env steps/s for {task}")
            return None
        return None if env_steps is None else env_steps / raw[task]

    demo_tasks: set[str] = set()
    for job in demo_jobs:
        task = job.task.name
        rate = rates.get("demo_s", {}).get(task)
        if rate is None:
            missing.add(f"demo recording seconds for {task}")
            demo_tasks.add(task)
        per_skill = demo_steps.get(task)
        if per_skill is None:
            floor_missing.add(f"env steps per demo for {task}")
        floor = env_floor(task, None if per_skill is None else job.n * sum(per_skill))
        acc["demos"].add(None if rate is None else rate * job.n, floor)

    guessed = at_budget = 0
    for job in stream_jobs:
        cls = train_class(job.cfg, job.train)
        n = job.train.steps
        if job.epochs is not None:
            n = (steps or {}).get(job.id)
            if n is None:
                n = epoch_steps(job, rates)
                guessed += n is not None
            if n is None:
                missing.add("training steps of epoch budgets (known once their demos are recorded)")
        if n is not None and job.train.patience is not None:
            fraction = rates.get("train_stop_fraction", {}).get(job.demos.task.name)
            if fraction is None:
                at_budget += 1
            else:
                n = max(1, round(n * fraction))
        rate = rates.get("train_step_s", {}).get(cls)
        if rate is None and n is not None:
            missing.add(f"training seconds per step for {cls}")
        gflops = rates.get("train_gflops_per_s", {}).get(cls)
        if gflops is None:
            floor_missing.add(f"bare training step GFLOP/s for {cls}")
        floor = (None if gflops is None or n is None
                 else train_step_flops(job.cfg, job.train.batch) * n / (gflops * 1e9))
        acc["training"].add(None if rate is None or n is None else rate * n, floor)
    if at_budget:
        notes.append(f"{at_budget} early-stopping streams at their full budget (an upper bound): no run has "
                     "measured where that task's streams stop")
    if guessed:
        notes.append(f"training steps of {guessed} epoch-budget streams from the measured steps per skill of a "
                     "demo times the demo count (their demos are not recorded yet)")

    no_env: set[str] = set()
    no_policy: set[str] = set()
    bounded: set[str] = set()
    env_s = policy_s = other_s = 0.0  # the evaluation's estimate, split
    for cell in cells:
        task = cell.task.name
        cls = policy_class(cell.method, plan.suite.model)
        env_rate = rates.get("env_steps_per_s", {}).get(task)
        steps_ep = rates.get("steps_per_episode", {}).get(task)
        other_ep = rates.get("episode_other_s", {}).get(task)
        table = rates.get("policy", {}).get(cls)
        if env_rate is None:
            missing.add(f"env steps/s for {task}")
        if steps_ep is None:
            missing.add(f"steps per episode for {task}")
        if other_ep is None:
            missing.add(f"seconds per episode beside env steps and policy calls for {task}")
        if env_rate is None or steps_ep is None or other_ep is None:
            no_env.add(task)
        if table is None:
            missing.add(f"policy seconds per call for '{cls}'")
            no_policy.add(cls)
        if str(marks.get(rate_name(("steps_per_episode", task)), "")).startswith(UPPER_BOUND):
            bounded.add(task)
        episodes = len(cell.eval_seeds)
        floor = env_floor(task, None if steps_ep is None else episodes * steps_ep)
        if env_rate is None or steps_ep is None or other_ep is None or table is None:
            acc["evaluation"].add(None, floor)
            continue
        batch = batch_size(cell.eval.batch, episodes, camera=cell.method.frame_source != "sim")
        calls = math.ceil(steps_ep / cell.eval.exec_horizon)
        batches = math.ceil(episodes / batch)
        env, policy = episodes * steps_ep / env_rate, batches * calls * call_seconds(table, batch)
        other = episodes * other_ep
        env_s, policy_s, other_s = env_s + env, policy_s + policy, other_s + other
        acc["evaluation"].add(env + policy + other, floor)
    if bounded:
        notes.append(f"steps per episode of {', '.join(sorted(bounded))} at the step budget: an upper bound "
                     "(episodes stop at their first success)")

    left_out = []
    if demo_tasks:
        left_out.append(f"demo recording of {_count(len(demo_tasks), 'task')}")
    if acc["training"].unknown:
        left_out.append(f"training of {_count(acc['training'].unknown, 'stream')}")
    if acc["evaluation"].unknown:
        why = [f"env rates of {_count(len(no_env), 'task')}"] if no_env else []
        why += [_count(len(no_policy), "policy class", "policy classes")] if no_policy else []
        left_out.append(f"evaluation of {_count(acc['evaluation'].unknown, 'cell')} ({', '.join(why)})")
    w = max(1, workers)
    stages = {s: acc[s].seconds / w for s in STAGES}
    shares = {s: rates.get(CORE_SHARE, {}).get(s) for s in STAGES}
    own = {s: stages[s] * (shares[s] or 1.0) for s in STAGES}  # the same work on cores of its own
    floors = {s: None if acc[s].jobs and acc[s].no_floor == acc[s].jobs else acc[s].floor / w for s in STAGES}
    ratios = {s: acc[s].both_seconds / acc[s].both_floor if acc[s].both_floor > 0 else None for s in STAGES}
    both = [sum(acc[s].both_seconds for s in STAGES), sum(acc[s].both_floor for s in STAGES)]
    return dict(seconds=sum(stages.values()), stages=stages, workers=w, missing=sorted(missing),
                lower_bound=any(acc[s].unknown for s in STAGES), left_out=left_out,
                jobs={s: acc[s].jobs for s in STAGES}, unknown={s: acc[s].unknown for s in STAGES},
                floors=floors, floor_s=sum(f for f in floors.values() if f is not None),
                ratios=ratios, ratio=both[0] / both[1] if both[1] > 0 else None,
                floor_missing=sorted(floor_missing), floor_partial={s: acc[s].no_floor for s in STAGES},
                evaluation_parts=dict(env=env_s / w, policy=policy_s / w, other=other_s / w), notes=notes,
                core_share=shares, own_cores_s=sum(own.values()))


def _count(n: int, one: str, many: str | None = None) -> str:
    return f"{n} {one if n == 1 else many or one + 's'}"


def duration(seconds: float) -> str:
    """Seconds as the estimate prints them: s under a minute, min under an hour, else h."""
    if seconds < 60:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.0f} min" if seconds < 3600 else f"{seconds / 3600:.1f} h"


def headline(est: dict[str, Any]) -> str:
    """The estimate's first line: the total, as a lower bound naming what it leaves out
    where it leaves something out."""
    w = f"with {_count(est['workers'], 'worker')}"
    if not est["lower_bound"]:
        parts = ", ".join(f"{k} {duration(v)}" for k, v in est["stages"].items() if v > 0)
        return f"estimate on this machine: {duration(est['seconds'])} {w}" + (f" ({parts})" if parts else "")
    leaves = f"(leaves out: {'; '.join(est['left_out'])})"
    if est["seconds"] <= 0:
        return f"estimate on this machine: unknown, nothing it needs is measured yet {leaves}"
    return f"estimate on this machine: at least {duration(est['seconds'])} {w} {leaves}"


def describe(est: dict[str, Any]) -> list[str]:
    """The estimate as lines for the terminal: the headline, then per stage its estimate,
    its floor and their ratio, then what is not measured yet."""
    lines = [f"  {headline(est)}"]
    rows = []
    for s in STAGES:
        seconds, floor, ratio = est["stages"][s], est["floors"][s], est["ratios"][s]
        jobs, unknown, no_floor = est["jobs"][s], est["unknown"][s], est["floor_partial"][s]
        if not jobs:
            continue  # nothing left of this stage
        text = "?" if unknown == jobs else ("at least " if unknown else "") + duration(seconds)
        floor_text = "?" if floor is None else ("at least " if no_floor else "") + duration(floor)
        rows.append((s, text, floor_text, "-" if ratio is None else f"{ratio:.1f}x"))
    if any(r[1] != "?" or r[2] != "?" for r in rows):
        lines.append(f"    {'stage':<11} {'estimate':>16} {'floor':>16} {'estimate/floor':>15}")
        lines += [f"    {s:<11} {t:>16} {f:>16} {r:>15}" for s, t, f, r in rows]
        lines.append("    floor: the stage's bare work at this machine's bare rates (training: counted FLOPs over "
                     "a bare forward+backward's GFLOP/s; demos and evaluation: env steps over the raw env's "
                     "steps/s), over the same workers")
        parts = est["evaluation_parts"]
        if parts["env"] + parts["policy"] + parts["other"] > 0:
            lines.append(f"    evaluation: {duration(parts['env'])} of env steps in the rollout loop, "
                         f"{duration(parts['policy'])} of policy calls, {duration(parts['other'])} of the rest "
                         "(resets, loading streams, records, traces)")
    shared = {s: v for s, v in est["core_share"].items() if v is not None and v < SHARED_BELOW
              and est["jobs"][s] and est["stages"][s] > 0}
    if shared:
        got = ", ".join(f"{s} {100 * v:.0f} %" for s, v in shared.items())
        lines.append(f"  note: the jobs whose rates these are got a share of their cores' time ({got}: CPU over "
                     "wall seconds, the rest went to other work on the machine); on cores of its own this work "
                     f"would take about {duration(est['own_cores_s'])}")
    lines += [f"  note: {n}" for n in est["notes"]]
    if est["missing"]:
        lines.append("  not measured yet (left out of the estimate; `validate --measure` or a run measures them):")
        lines += [f"    - {m}" for m in est["missing"]]
    if est["floor_missing"]:
        lines.append("  floor rates not measured yet (`validate --measure` or benchmarks/floor.py measures them):")
        lines += [f"    - {m}" for m in est["floor_missing"]]
    return lines
