"""Success against training steps on a task, to choose the default training budget (not a test).

    python benchmarks/learning_curve.py [--task PickCube] [--baseline start_frame] \
        [--steps 250 500 1000 1500] [--episodes 20]

Uses validation seeds (from 5_000), never the evaluation seeds. Prints one row per budget
with a 95% Wilson interval and the training seconds it cost.
"""

from __future__ import annotations

import argparse
import time

import torch

from msgbench.data.skills import skill_timeouts
from msgbench.policy.baselines import BASELINES, baseline_streams
from msgbench.policy.single import SingleStreamPolicy
from msgbench.policy.store import get_stream
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import TrainConfig
from msgbench.stats import wilson_interval
from msgbench.tasks.env import make_env
from msgbench.tasks.recording import get_demos
from msgbench.tasks.registry import get_task
from msgbench.tasks.rollout import VAL_SEED_START, RolloutConfig, run_episode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PickCube")
    parser.add_argument("--baseline", default="start_frame", choices=BASELINES)
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--steps", type=int, nargs="+", default=[250, 500, 1000, 1500])
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    spec = get_task(args.task)
    demos = get_demos(spec, args.demos, 0)
    timeouts = skill_timeouts([d.skill for d in demos.demos], spec.n_skills)
    env = make_env(spec)
    print(f"{spec.name} {args.baseline}, {args.demos} demos, {args.episodes} validation episodes")
    print(f"{'steps':>6} {'success':>8} {'95% CI':>14} {'train s':>8}")
    for steps in args.steps:
        t0 = time.perf_counter()
        streams = [get_stream(demos, c, StreamConfig(), TrainConfig(steps=steps))[0]
                   for c in baseline_streams(spec, args.baseline)]
        train_s = time.perf_counter() - t0
        policy = SingleStreamPolicy(streams)
        wins = sum(run_episode(spec, env, policy, VAL_SEED_START + i, RolloutConfig(skill_timeouts=timeouts)).success
                   for i in range(args.episodes))
        lo, hi = wilson_interval(wins, args.episodes)
        print(f"{steps:>6} {wins / args.episodes:>8.2f} [{lo:.2f}, {hi:.2f}] {train_s:>8.1f}", flush=True)
    env.close()


if __name__ == "__main__":
    main()
