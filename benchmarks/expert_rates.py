"""Scripted-expert success rate and seconds per demo, per task (not a test).

    python benchmarks/expert_rates.py [TASK ...] [--seeds 50] [--style planner waypoints]

Success is ManiSkill's own info["success"] at the expert's last step, over seeds 0..N-1,
per demo style (``tasks.motion.DEMO_STYLES``), with the most steps a demo took against
the task's budget.
"""

from __future__ import annotations

import argparse
import time

from msgbench.tasks.env import make_env
from msgbench.tasks.motion import DEMO_STYLES, ExpertBudgetExceeded, Motion
from msgbench.tasks.registry import all_tasks, get_task


def measure(name: str, seeds: int, verbose: bool = False,
            style: str = "planner") -> tuple[int, float, list[int], int]:
    spec = get_task(name)
    env = make_env(spec)
    ok, failed, most, t0 = 0, [], 0, time.perf_counter()
    try:
        for seed in range(seeds):
            env.reset(seed=seed)
            m = Motion(env, max_steps=spec.max_episode_steps, style=style)
            try:
                spec.expert(m)
            except ExpertBudgetExceeded:
                pass
            ok += m.success
            most = max(most, m.n_steps)
            if not m.success:
                failed.append(seed)
            if verbose:
                print(f"  {name} seed {seed}: success={m.success} steps={m.n_steps}", flush=True)
    finally:
        env.close()
    return ok, (time.perf_counter() - t0) / seeds, failed, most


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tasks", nargs="*", help="task names (default: all)")
    parser.add_argument("--seeds", type=int, default=50)
    parser.add_argument("--style", nargs="+", choices=DEMO_STYLES, default=["planner"])
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args()
    names = args.tasks or list(all_tasks())
    print(f"{'task':<20} {'style':<10} {'success':>12} {'s/demo':>8} {'steps':>9}  failed seeds")
    for name in names:
        for style in args.style:
            ok, secs, failed, most = measure(name, args.seeds, args.verbose, style)
            budget = get_task(name).max_episode_steps
            print(f"{name:<20} {style:<10} {ok:>4}/{args.seeds:<3} {ok / args.seeds:>4.0%} {secs:>8.2f} "
                  f"{most:>4}/{budget:<4}  {failed}", flush=True)


if __name__ == "__main__":
    main()
