"""Env steps/s raw vs through the rollout loop with a trivial policy, side by side (not a test).

    python benchmarks/rollout_overhead.py [--task PickCube] [--steps 400]

The trivial policy returns the current EE pose as its whole chunk, so the loop's own
work (pose reads, action conversion, bookkeeping) is what differs. Goal: < 20 % overhead.
"""

from __future__ import annotations

import argparse
import time

import torch

import msgbench.geometry as g
from msgbench.policy.api import Chunk
from msgbench.tasks.env import make_env, root_pose, tcp_pose
from msgbench.tasks.registry import get_task
from msgbench.tasks.rollout import RolloutConfig, run_episode


class HoldPolicy:
    """Holds the current EE pose, gripper open, progress 0 (never switches skill)."""

    def __init__(self, horizon: int = 16):
        self.horizon = horizon

    def reset(self, seeds=None) -> None:
        pass

    def predict(self, ee_pose, held, gripper, *, skill, episodes=None) -> Chunk:
        B = ee_pose.shape[0]
        return Chunk(poses=ee_pose[:, None].expand(B, self.horizon, 7),
                     gripper=torch.ones(B, self.horizon, dtype=ee_pose.dtype),
                     progress=torch.zeros(B, self.horizon, dtype=ee_pose.dtype))


def raw_steps(env, steps: int, seed: int) -> float:
    env.reset(seed=seed)
    action = g.pose_to_ee_action(tcp_pose(env), root_pose(env), gripper=torch.ones(1, dtype=torch.float64))
    action = action.to(torch.float32)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    return steps / (time.perf_counter() - t0)


def loop_steps(spec, env, steps: int, seed: int) -> float:
    cfg = RolloutConfig(max_steps=steps, stop_on_success=False)
    ep = run_episode(spec, env, HoldPolicy(), seed, cfg)
    return ep.steps / ep.wall_time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PickCube")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    spec = get_task(args.task)
    env = make_env(spec, max_episode_steps=args.steps + 10)
    raw, loop = [], []
    try:
        raw_steps(env, 20, 0)  # warm up
        for r in range(args.repeats):  # interleaved, so drift hits both alike
            raw.append(raw_steps(env, args.steps, r))
            loop.append(loop_steps(spec, env, args.steps, r))
    finally:
        env.close()
    best_raw, best_loop = max(raw), max(loop)
    print(f"task {spec.name}, {args.steps} steps x {args.repeats} (best of each)")
    print(f"raw env          {best_raw:8.1f} steps/s")
    print(f"rollout loop     {best_loop:8.1f} steps/s")
    print(f"loop / raw       {best_loop / best_raw:8.3f}   overhead {100 * (1 - best_loop / best_raw):.1f} %")


if __name__ == "__main__":
    main()
