"""``msgbench validate --measure``: every rate the estimate and its floors need that the
cache does not hold yet, measured there and then, a few seconds each, and stored in
``rates.json`` as a run stores it, marked provisional (a run's first measurement of a rate
replaces a provisional value instead of being averaged with it).

- **demo seconds** (per task with a demo set to record): two demos recorded into a
  temporary folder; the second's time is one demo's, the first's beyond it the set-up
  (making the env), shared by the suite's demo count.
- **env steps per skill of a demo** (per task): from those demos, or from the suite's demo
  set where the cache holds it. They give the demos' floor, and the step count of an
  epoch budget: a skill's samples are its demo actions, so the steps follow from the demo
  count (``rates.epoch_steps``; an estimate, said so, until the suite's demos are recorded:
  then ``validate`` counts them from the demos). The same demos give the untrained
  streams below their statistics.
- **raw env steps/s** (per task): a plain env stepped with a constant action, the best of
  three short runs (``run.floor``).
- **env steps/s** and **an episode's other seconds** (per task): envs of the first cell's
  batch size (at most ``LOOP_ENVS``) kept from a short episode, then ``LOOP_STEPS`` steps
  inside the rollout loop under the untrained policy of the task's first cell: the env
  rate, and the episode's seconds beside its env steps and policy calls (the reset that
  rebuilds a kept env's scene, the loop's records).
- **steps per episode** (per task): the step budget (the eval's ``max_steps``, else the
  task's): exact where episodes run to it, an upper bound where they stop at their first
  success (said so in the estimate). Nothing is run for it.
- **policy seconds per call** (per cost class, at each batch size the suite's cells use):
  a real policy of the class (``run.stages.build_policy``) over untrained streams of the
  suite's network (their statistics from the recorded demos), a few ``predict`` calls
  after a warm-up one (as many as fit in a few seconds; a call longer than that is its
  own measurement), on rows taken along a demo (its EE poses, frames, skills).
- **training seconds per step** (per training class): a few steps of the real training
  loop (``policy.train.train_stream``) after a warm-up step, and the bare forward and
  backward's GFLOP/s of that network (``run.floor``).

Torch runs with the threads a run's worker gets (cores // workers). The floor's bare rates
(raw env steps/s, bare GFLOP/s) are measured first, alone; every other rate is measured
beside ``min(workers, cores) - 1`` processes running bare training steps
(``run.floor.busy_neighbours``): in a run the other workers are busy too, and the cores
slow each other.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from msgbench.data.dataset import stream_samples
from msgbench.data.demos import load_demo_set
from msgbench.frames import EE_FRAME
from msgbench.policy.train import build_stream, train_stream
from msgbench.run import floor, rates
from msgbench.run.stages import EVAL_DTYPE, batch_size, build_policy
from msgbench.run.status import demos_cached, work_todo
from msgbench.suite.plan import task_spec
from msgbench.tasks.motion import DTYPE

DEMOS = 2  # recorded per task: the first pays the set-up, the second is one demo's time
RAW_STEPS = 25  # raw env steps timed, RAW_REPEATS times (the best counts), after RAW_WARMUP
RAW_REPEATS = 3
RAW_WARMUP = 10
LOOP_ENVS = 8  # envs (at most: the cell's batch size) run LOOP_STEPS steps in the rollout loop ...
LOOP_STEPS = 32
WARM_STEPS = 4  # ... after an episode of WARM_STEPS on the same envs (a kept env is rebuilt at its reset)
POLICY_CALLS = 3  # timed predict calls at most, after one warm-up call ...
POLICY_BUDGET_S = 5.0  # ... within this budget
TRAIN_STEPS = 10  # timed training steps, after one warm-up step
BARE_STEPS = 3  # timed bare forward+backward steps, BARE_REPEATS times (the best counts), after a warm-up
BARE_REPEATS = 3
NOTE = "validate --measure"


def _first(items, key):
    out: dict = {}
    for item in items:
        out.setdefault(key(item), item)
    return out


def needed(plan, todo, to_record, to_train, table: dict[str, Any]) -> dict[str, dict]:
    """What to measure: rate kind -> {task or class: the job or cell to measure it on}."""
    model = plan.suite.model
    have = lambda name, key: key in table.get(name, {})  # noqa: E731
    demo_tasks = {j.task.name for j in to_record}
    floor_tasks = demo_tasks | {c.task.name for c in todo}
    epoch_tasks = {j.demos.task.name for j in to_train if j.epochs is not None}
    out: dict[str, dict] = dict(
        demo_s={t: j for t, j in _first(to_record, lambda j: j.task.name).items() if not have("demo_s", t)},
        demo_skill_steps={t: j for t, j in _first([*to_record, *(j.demos for j in to_train)],
                                                  lambda j: j.task.name).items()
                          if t in demo_tasks | epoch_tasks and not have("demo_skill_steps", t)},
        raw_env_steps_per_s={t: c for t, c in _first([*todo, *to_record], lambda c: c.task.name).items()
                             if t in floor_tasks and not have("raw_env_steps_per_s", t)},
        env_steps_per_s={t: c for t, c in _first(todo, lambda c: c.task.name).items()
                         if not have("env_steps_per_s", t) or not have("episode_other_s", t)},
        steps_per_episode={t: c for t, c in _first(todo, lambda c: c.task.name).items()
                           if not have("steps_per_episode", t)},
        policy={k: c for k, c in _first(todo, lambda c: rates.policy_class(c.method, model)).items()
                if not have("policy", k)},
        train_step_s={k: j for k, j in _first(to_train, lambda j: rates.train_class(j.cfg, j.train)).items()
                      if not have("train_step_s", k)},
        train_gflops_per_s={k: j for k, j in _first(to_train, lambda j: rates.train_class(j.cfg, j.train)).items()
                            if not have("train_gflops_per_s", k)},
    )
    return {k: v for k, v in out.items() if v}


class _Measurer:
    def __init__(self, plan, todo, cache: Path | None, root: Path, echo: Callable[[str], None]):
        self.plan, self.todo, self.cache, self.root, self.echo = plan, todo, cache, root, echo
        self.demos: dict[str, Any] = {}  # task -> DemoSet
        self.measured: list[dict[str, Any]] = []

    def store(self, path: tuple[str, ...], value, how: str, seconds: float, *, provisional: str | None = None) -> None:
        rates.update_rates({path: value}, self.cache, {path: provisional or f"{NOTE}: {how}"})
        self.measured.append(dict(rate=rates.rate_name(path), value=value, how=how, seconds=seconds))
        shown = (f"{value:.4g}" if isinstance(value, float)
                 else "[" + ", ".join(f"{v:.0f}" for v in value) + "]" if isinstance(value, list) else str(value))
        self.echo(f"  measured {rates.rate_name(path)}: {shown} ({how}; {seconds:.1f} s)")

    # ------------------------------------------------------------ demos
    def demo_set(self, job):
        """The task's demos: those recorded here already, else the suite's set where the cache
        holds it, else DEMOS recorded now."""
        task = job.task.name
        if task not in self.demos:
            cached = [j for j in self.plan.demo_jobs.values()
                      if j.task.name == task and demos_cached(j, self.cache)]
            self.demos[task] = load_demo_set(cached[0].path(self.cache)) if cached else self.record(job)[0]
        return self.demos[task]

    def record(self, job):
        """DEMOS demos of the job's task recorded into the temporary folder: (the set, the
        seconds of the first beyond one demo (the set-up), the seconds of one demo)."""
        from msgbench.tasks.recording import write_demo_set

        task = job.task.name
        stamps = [time.perf_counter()]
        dest = self.root / "demos" / f"{task}-{len(list(self.root.glob('demos/*')))}"
        write_demo_set(job.spec, DEMOS, job.seed, dest,
                       progress=lambda done, n: stamps.append(time.perf_counter()))
        one = stamps[-1] - stamps[-2]
        return load_demo_set(dest), max(0.0, stamps[1] - stamps[0] - one), one

    def demo_s(self, task: str, job) -> None:
        t0 = time.perf_counter()
        ds, setup, one = self.record(job)
        self.demos.setdefault(task, ds)
        self.store(("demo_s", task), one + setup / max(job.n, 1),
                   f"{DEMOS} demos recorded: {one:.2f} s a demo, {setup:.2f} s of set-up shared by {job.n}",
                   time.perf_counter() - t0)

    def demo_skill_steps(self, task: str, job) -> None:
        t0 = time.perf_counter()
        ds = self.demo_set(job)
        steps = rates.skill_steps(ds.demos, task_spec(job.task).n_skills)
        self.store(("demo_skill_steps", task), steps, f"mean env steps per skill of {len(ds.demos)} demos",
                   time.perf_counter() - t0)

    # ------------------------------------------------------------ envs
    def raw_env_steps_per_s(self, task: str, job) -> None:
        t0 = time.perf_counter()
        env = floor.make_raw_env(task_spec(job.task))
        try:
            rate = floor.raw_env_steps_per_s(env, RAW_STEPS, RAW_WARMUP, RAW_REPEATS)
        finally:
            env.close()
        self.store(("raw_env_steps_per_s", task), rate,
                   f"best of {RAW_REPEATS} x {RAW_STEPS} steps of a plain env, constant action",
                   time.perf_counter() - t0)

    def env_steps_per_s(self, task: str, cell) -> None:
        """The rollout loop's env rate, and an episode's seconds beside its env steps and
        policy calls (the reset that rebuilds its scene, the loop's records) from the same
        episode, run as a cell runs its episodes: its rollout options, on an env kept from
        a short episode before it (a kept env is rebuilt at its next reset)."""
        from msgbench.tasks.env import make_envs
        from msgbench.tasks.rollout import LoopTiming, run_episodes

        t0 = time.perf_counter()
        spec = task_spec(cell.task)
        policy = self.policy(cell)
        rows = min(LOOP_ENVS, batch_size(cell.eval.batch, len(cell.eval_seeds)))
        seeds = list(cell.eval_seeds[:rows])
        envs = make_envs(spec, rows, variation=dict(cell.variation_options) or None)
        timing = LoopTiming()
        config = dataclasses.replace(cell.eval.rollout_config(), max_steps=LOOP_STEPS)
        try:
            run_episodes(spec, envs, policy, seeds, dataclasses.replace(config, max_steps=WARM_STEPS))
            t1 = time.perf_counter()
            run_episodes(spec, envs, policy, seeds, config, timing=timing)
            wall = time.perf_counter() - t1
        finally:
            envs.close()
        how = f"{rows} env{'s' if rows > 1 else ''} x {LOOP_STEPS} steps in the rollout loop, untrained policy"
        self.store(("env_steps_per_s", task), timing.env_steps / max(timing.env, 1e-9), how,
                   time.perf_counter() - t0)
        self.store(("episode_other_s", task), max(0.0, wall - timing.env - timing.policy) / rows,
                   f"{how}: seconds per episode beside env steps and calls (its reset, the loop's records)", 0.0)

    def steps_per_episode(self, task: str, cell) -> None:
        budget = task_spec(cell.task).max_episode_steps
        steps = float(min(cell.eval.max_steps or budget, budget))
        if cell.eval.stop_on_success:
            how = f"{rates.UPPER_BOUND}: the step budget, {steps:.0f} (episodes stop at their first success)"
        else:
            how = f"the step budget, {steps:.0f}: exact (episodes run to it)"
        self.store(("steps_per_episode", task), steps, how, 0.0, provisional=f"{how} ({NOTE})")

    # ------------------------------------------------------------ policies
    def streams(self, cell) -> list[list]:
        """Untrained streams of the cell (per skill), statistics from the task's demos."""
        ds = self.demo_set(cell.demos)
        out = []
        for skill in cell.streams:
            models = []
            for job in skill:
                c = job.choice
                samples = stream_samples(ds.demos, c.skill, c.frame, job.cfg.horizon, job.cfg.frame_rule, c.context)
                models.append(build_stream(samples, job.cfg, frame=c.frame, skill=c.skill,
                                           task=cell.task.name).eval().to(EVAL_DTYPE))
            out.append(models)
        return out

    def policy(self, cell):
        return build_policy(cell.method, self.streams(cell), self.demo_set(cell.demos), seed=cell.seed,
                            exec_horizon=cell.eval.exec_horizon)

    def inputs(self, cell, rows: int):
        """Policy inputs of ``rows`` rows taken evenly along the first demo: EE poses, held
        frames, gripper and skill at each step."""
        spec = task_spec(cell.task)
        demo = self.demo_set(cell.demos).demos[0]
        n = len(demo.skill)
        at = torch.linspace(0, n - 1, rows).round().long()
        as_t = lambda a: torch.as_tensor(a, dtype=DTYPE)[at]  # noqa: E731
        ee = as_t(demo.ee_pose)
        names = [f for f in spec.frame_readers if any(f in s.stream_frames for s in spec.skills)]
        held = {EE_FRAME: ee.clone(), **{f: as_t(demo.frames[f]) for f in names if f in demo.frames}}
        grip = torch.as_tensor(demo.gripper, dtype=DTYPE)[(at - 1).clamp(min=0)]
        grip[at == 0] = 1.0
        skill = torch.as_tensor(demo.skill, dtype=torch.long)[at.clamp(max=n - 1)]
        return ee, held, grip, skill

    def policy_rate(self, cls: str, cell) -> None:
        t0 = time.perf_counter()
        policy = self.policy(cell)
        sizes = sorted({batch_size(c.eval.batch, len(c.eval_seeds), camera=c.method.frame_source != "sim")
                        for c in self.todo if rates.policy_class(c.method, self.plan.suite.model) == cls})
        for rows in sizes:
            ts = time.perf_counter()
            ee, held, grip, skill = self.inputs(cell, rows)
            policy.reset(list(range(rows)))
            episodes = torch.arange(rows)
            tc = time.perf_counter()
            policy.predict(ee, held, grip, skill=skill.clone(), episodes=episodes)  # warm-up
            first = time.perf_counter() - tc
            # as many calls as fit the budget (at least one); a call longer than the budget
            # counts itself: its warm-up is a small part of it
            calls = 0 if first >= POLICY_BUDGET_S else max(1, min(POLICY_CALLS, int(POLICY_BUDGET_S / first)))
            tc = time.perf_counter()
            for _ in range(calls):
                policy.predict(ee, held, grip, skill=skill.clone(), episodes=episodes)
            per_call = (time.perf_counter() - tc) / calls if calls else first
            how = (f"{calls} call{'s' if calls > 1 else ''} after a warm-up one" if calls else "one call")
            how += f" of {rows} rows"
            self.store(("policy", cls, str(rows)), per_call, f"{how}, untrained streams ({cell.method.label()})",
                       time.perf_counter() - (t0 if rows == sizes[0] else ts))

    # ------------------------------------------------------------ training
    def train_step_s(self, cls: str, job) -> None:
        t0 = time.perf_counter()
        ds = self.demo_set(job.demos)
        c = job.choice
        samples = stream_samples(ds.demos, c.skill, c.frame, job.cfg.horizon, job.cfg.frame_rule, c.context)
        stamps: list[float] = []
        train = dataclasses.replace(job.train, steps=TRAIN_STEPS + 1)
        train_stream(samples, job.cfg, train, frame=c.frame, skill=c.skill, task=job.demos.task.name,
                     progress=lambda step, loss: stamps.append(time.perf_counter()))
        self.store(("train_step_s", cls), (stamps[-1] - stamps[0]) / TRAIN_STEPS,
                   f"{TRAIN_STEPS} training steps after a warm-up one", time.perf_counter() - t0)

    def train_gflops_per_s(self, cls: str, job) -> None:
        t0 = time.perf_counter()
        rate = floor.bare_step_gflops(job.cfg, job.train.batch, BARE_STEPS, repeats=BARE_REPEATS)
        flops = floor.train_step_flops(job.cfg, job.train.batch)
        self.store(("train_gflops_per_s", cls), rate,
                   f"best of {BARE_REPEATS} x {BARE_STEPS} bare forward+backward steps of {flops / 1e9:.2f} GFLOP",
                   time.perf_counter() - t0)


FLOOR_KINDS = ("raw_env_steps_per_s", "train_gflops_per_s")  # measured alone: one core's bare work
ORDER = ("demo_s", "demo_skill_steps", "env_steps_per_s", "steps_per_episode", "train_step_s", "policy")


def measure_missing(suite, suite_dir: Path, cache: Path | None = None, workers: int | None = None,
                    echo: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Measure every rate the suite's estimate or floors need that the cache lacks, store
    each in ``rates.json`` as it is measured (provisional), and return what was measured:
    {rate, value, how, seconds}. A rate that cannot be measured is reported and skipped."""
    plan, todo, to_record, to_train = work_todo(suite, suite_dir, cache)
    todo_list = needed(plan, todo, to_record, to_train, rates.load_rates(cache))
    if not todo_list:
        echo("  every rate the estimate needs is measured already")
        return []
    cpus = os.cpu_count() or 1
    threads = max(1, cpus // (workers or cpus))
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    count = sum(len(v) for v in todo_list.values())
    echo(f"measuring {count} missing rates ({threads} torch thread{'s' if threads > 1 else ''}, as a worker has):")
    # the other workers of a run, busy while the rates a run's jobs see are measured
    neighbours = max(0, min(workers or cpus, cpus) - 1) if any(k in todo_list for k in ORDER) else 0
    load = next(iter(to_train), None)  # a stream job of the suite: its network is the load
    try:
        with tempfile.TemporaryDirectory(prefix="msgbench-measure-") as root:
            m = _Measurer(plan, todo, cache, Path(root), echo)

            def run(kinds) -> None:
                for kind in kinds:
                    for key, item in todo_list.get(kind, {}).items():
                        try:
                            getattr(m, "policy_rate" if kind == "policy" else kind)(key, item)
                        except Exception as e:  # one rate that cannot be measured leaves the others
                            echo(f"  could not measure {kind} for {key}: {type(e).__name__}: {e}")

            run(FLOOR_KINDS)
            if neighbours:
                echo(f"  the rest beside {neighbours} busy process{'es' if neighbours > 1 else ''} "
                     "(a run's other workers)")
            with floor.busy_neighbours(neighbours, load.cfg if load else None, load.train.batch if load else 128):
                run(ORDER)
    finally:
        torch.set_num_threads(before)
    echo(f"measured {len(m.measured)} rates in {time.perf_counter() - t0:.0f} s, stored in "
         f"{rates.rates_path(cache)} (provisional: a run's measurements replace them)")
    return m.measured
