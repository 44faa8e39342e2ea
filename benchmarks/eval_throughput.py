"""Evaluation throughput: a cell's episodes one by one (B=1) against batched (not a test).

    python benchmarks/eval_throughput.py [--tasks PickCube StackCube] [--episodes 30] \
        [--batches 10 30] [--train-steps 800] [--json]

One process, one torch thread, one cell at a time, as one Ray worker runs a cell. Streams
are trained once on 10 demos (or reused from the stream cache). For each task and method
(object_frame, MSG ensemble, MSG flow + MCMC, particle_2d with K=8 under the ensemble) the
same validation seeds run serially (one env, B=1) and in batches of B, through the
production policy builder (``run.stages.build_policy``, float64 streams) and the
production loop (``tasks.rollout.run_episodes``). Timings include making and resetting
the envs, as a cell pays them; closing them is left out, since a worker keeps its envs. In
the same run the raw env is stepped with a fixed action (no policy; the best of three
300-step runs), for the loop / raw env steps/s ratio. What it measures also refreshes the
rates that ``msgbench validate`` estimates from (``run.rates``), at each batch size. With ``--json`` the last line holds
every figure, and the ratios ``speedup_<method>_b<B>`` (batched over serial episodes/s),
``loop_over_raw_<method>_b<B>`` (env steps/s through the loop, making the envs left out,
over the raw env's) and ``cell_over_raw_<method>_b<B>`` (the same with making the envs in).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import time
from types import SimpleNamespace

import torch
from rollout_overhead import raw_steps

from msgbench.data.skills import skill_timeouts
from msgbench.policy.baselines import baseline_streams, msg_streams
from msgbench.policy.store import get_stream
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import TrainConfig
from msgbench.run import rates
from msgbench.run.stages import EVAL_DTYPE, build_policy
from msgbench.suite.schema import Method, ModelOptions
from msgbench.tasks.env import make_envs
from msgbench.tasks.recording import get_demos
from msgbench.tasks.registry import get_task
from msgbench.tasks.rollout import VAL_SEED_START, LoopTiming, RolloutConfig, run_episodes

MODEL = ModelOptions()  # the suites' default network, which StreamConfig() trains
METHODS = {
    "object_frame": dict(baseline="object_frame"),
    "ensemble": dict(composer="ensemble", weighting="exponential"),
    "mcmc": dict(composer="mcmc", weighting="exponential"),
    "particle_2d": dict(composer="ensemble", weighting="particle_2d", particles=8),
}


def streams_for(spec, demos, method: Method, train: TrainConfig):
    choices = msg_streams(spec) if method.is_msg else [[c] for c in baseline_streams(spec, method.baseline)]
    return [[get_stream(demos, c, StreamConfig(), train)[0].to(EVAL_DTYPE) for c in skill] for skill in choices]


def run_cell(spec, policy, seeds, batch: int, cfg: RolloutConfig) -> dict:
    """The cell's episodes in batches of ``batch`` (envs made once, reused by later batches)."""
    t0 = time.perf_counter()
    envs, episodes, timing, setup, teardown = None, [], LoopTiming(), 0.0, 0.0
    try:
        for start in range(0, len(seeds), batch):
            part = seeds[start:start + batch]
            if envs is None or envs.num_envs != len(part):
                if envs is not None:
                    envs.close()
                ts = time.perf_counter()
                envs = make_envs(spec, len(part))
                setup += time.perf_counter() - ts
            episodes += run_episodes(spec, envs, policy, part, cfg, timing=timing)
        wall = time.perf_counter() - t0  # closing the envs left out: a worker keeps them (run.stages.EnvPool)
    finally:
        if envs is not None:
            tc = time.perf_counter()
            envs.close()
            teardown = time.perf_counter() - tc
    steps = sum(ep.steps for ep in episodes)
    return dict(seconds=wall, setup_seconds=setup, teardown_seconds=teardown, loop_steps_per_s=steps / (wall - setup),
                episodes_per_s=len(episodes) / wall, steps=steps, steps_per_s=steps / wall,
                success=sum(ep.success for ep in episodes) / len(episodes), episodes=episodes,
                timing=dataclasses.asdict(timing))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["PickCube", "StackCube"])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--batches", type=int, nargs="+", default=[10, 30])
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--train-steps", type=int, default=800, help="per stream (the smoke suite's budget)")
    parser.add_argument("--json", action="store_true", help="print every figure as JSON on the last line")
    args = parser.parse_args()
    torch.set_num_threads(1)
    train = TrainConfig(steps=args.train_steps)
    seeds = [VAL_SEED_START + i for i in range(args.episodes)]
    figures: dict = {"episodes": args.episodes, "train_steps": args.train_steps, "tasks": {}}
    for task in args.tasks:
        spec = get_task(task)
        demos = get_demos(spec, args.demos, 0)
        cfg = RolloutConfig(stop_on_success=True,
                            skill_timeouts=skill_timeouts([d.skill for d in demos.demos], spec.n_skills))
        envs = make_envs(spec, 1)  # the env the loop drives (made as evaluation makes it)
        raw = max(raw_steps(envs.envs[0], 300, seed) for seed in seeds[:3])  # best of 3: one sample is noisy
        envs.close()
        rows = figures["tasks"][task] = {"raw_env_steps_per_s": raw}
        print(f"{task}: raw env {raw:.0f} steps/s; {args.episodes} validation episodes a cell", flush=True)
        print(f"  {'method':<13} {'B':>3} {'episodes/s':>10} {'steps/s':>8} {'loop/raw':>8} {'speed-up':>8} "
              f"{'cell/raw':>8} {'success':>7} {'peak MB':>7}")
        for name in args.methods:
            method = Method(**METHODS[name])
            skills = streams_for(spec, demos, method, train)
            policy = build_policy(method, skills, demos, seed=0, exec_horizon=cfg.exec_horizon)
            serial = None
            for batch in [1, *[b for b in args.batches if b <= args.episodes]]:
                r = run_cell(spec, policy, seeds, batch, cfg)
                rates.update_eval_rates(SimpleNamespace(task=SimpleNamespace(name=task), method=method), r, MODEL)
                del r["episodes"]
                serial = serial or r
                r["loop_over_raw"] = r["loop_steps_per_s"] / raw  # through the loop: without making the envs
                r["cell_over_raw"] = r["steps_per_s"] / raw  # what a cell gets: making the envs included
                r["speedup"] = r["episodes_per_s"] / serial["episodes_per_s"]
                r["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
                rows[f"{name}_b{batch}"] = r
                print(f"  {name:<13} {batch:>3} {r['episodes_per_s']:>10.2f} {r['steps_per_s']:>8.0f} "
                      f"{r['loop_over_raw']:>8.2f} {r['speedup']:>7.2f}x {r['cell_over_raw']:>8.2f} "
                      f"{r['success']:>7.2f} {r['peak_rss_mb']:>7.0f}", flush=True)
                if batch > 1:
                    figures.setdefault(f"speedup_{name}_b{batch}", []).append(r["speedup"])
                    figures.setdefault(f"loop_over_raw_{name}_b{batch}", []).append(r["loop_over_raw"])
                    figures.setdefault(f"cell_over_raw_{name}_b{batch}", []).append(r["cell_over_raw"])
    for key, value in list(figures.items()):  # ratios: the mean over tasks
        if isinstance(value, list):
            figures[key] = sum(value) / len(value)
    if args.json:
        print(json.dumps(figures))


if __name__ == "__main__":
    main()
