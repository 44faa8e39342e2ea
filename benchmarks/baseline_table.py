"""Baselines and MSG compositions on real ManiSkill episodes: success with 95% Wilson intervals
(not a test).

    python benchmarks/baseline_table.py --tasks PickCube StackCube --demos 10 --episodes 30 \
        [--baselines start_frame object_frame acpl global msg:ensemble:exponential msg:mcmc:logvar_2d]

A method is a baseline name or ``msg:<composer>:<weighting>``; every MSG method reuses
the cached streams (only the composition changes).

Streams are cached (MSGBENCH_CACHE), so a rerun only evaluates; results are appended to
--out as JSON lines, and finished (task, baseline) rows are skipped on a rerun.
Evaluation seeds start at 10_000, disjoint from the demo seeds (0..). For tuning and bug
hunting use ``--validation``: episode seeds from 5_000 instead (rows record their first seed).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from msgbench.compose.config import ComposeConfig
from msgbench.compose.policy import MSGPolicy
from msgbench.data.skills import skill_timeouts
from msgbench.policy.baselines import BASELINES, baseline_streams, msg_streams
from msgbench.policy.single import SingleStreamPolicy
from msgbench.policy.store import get_stream
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import TrainConfig
from msgbench.stats import wilson_interval
from msgbench.tasks.env import make_env
from msgbench.tasks.recording import get_demos
from msgbench.tasks.registry import get_task
from msgbench.tasks.rollout import (
    EVAL_SEED_START,
    VAL_SEED_START,
    RolloutConfig,
    run_episode,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["PickCube", "StackCube"])
    parser.add_argument("--baselines", nargs="+", default=list(BASELINES))
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--train-steps", type=int, default=TrainConfig().steps)
    parser.add_argument("--seed", type=int, default=0, help="training seed (the demos are seeds 0..N-1)")
    parser.add_argument("--particles", type=int, default=16, help="K for particle weightings")
    parser.add_argument("--validation", action="store_true",
                        help=f"episode seeds from {VAL_SEED_START} (validation) instead of {EVAL_SEED_START}")
    parser.add_argument("--out", type=Path, default=Path("results/benchmarks/baseline_table.jsonl"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    first_seed = VAL_SEED_START if args.validation else EVAL_SEED_START
    done = set()
    if args.out.exists():
        for line in args.out.read_text().splitlines():
            r = json.loads(line)
            done.add((r["task"], r["baseline"], r["demos"], r["episodes"], r["train_steps"], r.get("seed", 0),
                      r.get("first_seed", EVAL_SEED_START)))
    cfg, train = StreamConfig(), TrainConfig(steps=args.train_steps, seed=args.seed)
    for task in args.tasks:
        spec = get_task(task)
        demos = get_demos(spec, args.demos, 0)
        timeouts = skill_timeouts([d.skill for d in demos.demos], spec.n_skills)
        env = make_env(spec)
        for base in args.baselines:
            if (task, base, args.demos, args.episodes, args.train_steps, args.seed, first_seed) in done:
                continue
            t0 = time.perf_counter()
            train_s = 0.0

            def stream(choice, demos=demos):
                nonlocal train_s
                t1 = time.perf_counter()
                model, cached = get_stream(demos, choice, cfg, train)
                train_s += 0.0 if cached else time.perf_counter() - t1
                return model

            if base.startswith("msg:"):
                _, composer, weighting = base.split(":")
                skills = [[stream(c) for c in skill] for skill in msg_streams(spec)]
                particles, starts = None, None
                if weighting.startswith("particle"):  # K particles from the demos' EE start poses
                    starts = torch.stack([torch.as_tensor(d.ee_pose[0]) for d in demos.demos])
                    particles = args.particles
                cfg = ComposeConfig(composer, weighting=weighting, particles=particles)
                policy = MSGPolicy(skills, cfg, seed=args.seed, start_poses=starts)
            else:
                policy = SingleStreamPolicy([stream(c) for c in baseline_streams(spec, base)], seed=args.seed)
            wins, t_eval = 0, time.perf_counter()
            for i in range(args.episodes):
                ep = run_episode(spec, env, policy, first_seed + i,
                                 RolloutConfig(stop_on_success=True, skill_timeouts=timeouts))
                wins += ep.success
            lo, hi = wilson_interval(wins, args.episodes)
            row = {"task": task, "baseline": base, "seed": args.seed, "first_seed": first_seed, "demos": args.demos,
                   "episodes": args.episodes, "train_steps": args.train_steps, "success": wins / args.episodes,
                   "successes": wins, "ci95": [lo, hi], "train_seconds": train_s,
                   "eval_seconds": time.perf_counter() - t_eval, "total_seconds": time.perf_counter() - t0}
            print(json.dumps(row), flush=True)
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")
        env.close()


if __name__ == "__main__":
    main()
