"""What a cell pays before its first step, side by side (not a test).

    python benchmarks/env_reuse.py [--task PickCube] [--envs 30] [--repeats 3]

- a fresh worker process: starting Python and importing the evaluation stage and
  ManiSkill's envs (what a Ray worker of one task only, ``max_calls=1``, pays per cell);
- new envs: making ``--envs`` envs and their first reset (a cell without kept envs);
- kept envs: the reset of ``--envs`` envs that have run an episode, which rebuilds their
  scenes (ManiSkill's ``reconfigure``; ``run.stages.EnvPool``).

Each is timed ``--repeats`` times, interleaved, and the best is printed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import torch

import msgbench.geometry as g
from msgbench.tasks.env import make_envs, root_pose, tcp_pose
from msgbench.tasks.registry import get_task


def worker_start() -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import msgbench.run.stages, mani_skill.envs"], check=True)
    return time.perf_counter() - t0


def new_envs(spec, n: int, seeds: list[int]) -> float:
    t0 = time.perf_counter()
    envs = make_envs(spec, n)
    envs.reset(seeds)
    secs = time.perf_counter() - t0
    envs.close()
    return secs


def kept_envs(envs, seeds: list[int]) -> float:
    for env in envs.envs:  # one step each, so that the next reset rebuilds the scene
        env.step(g.pose_to_ee_action(tcp_pose(env), root_pose(env), gripper=torch.ones(1, dtype=torch.float64))
                 .to(torch.float32))
    t0 = time.perf_counter()
    envs.reset(seeds)
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PickCube")
    parser.add_argument("--envs", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    spec = get_task(args.task)
    seeds = list(range(5000, 5000 + args.envs))
    kept = make_envs(spec, args.envs)
    kept.reset(seeds)
    times: dict[str, list[float]] = {"fresh worker process": [], "new envs": [], "kept envs": []}
    try:
        for _ in range(args.repeats):
            times["fresh worker process"].append(worker_start())
            times["new envs"].append(new_envs(spec, args.envs, seeds))
            times["kept envs"].append(kept_envs(kept, seeds))
    finally:
        kept.close()
    print(f"{spec.name}, {args.envs} envs, best of {args.repeats}:")
    for name, ts in times.items():
        print(f"  {name:22s} {min(ts):6.2f} s")


if __name__ == "__main__":
    main()
