"""The scripted experts at every variation level: what the demo recorder sees (not a test).

    python benchmarks/level_experts.py [TASK ...] [--demos 30] [--seed 0] [--json out.json]

For each task (default: every task with levels besides ``default``) and each of its levels
(``msgbench.tasks.levels``), records ``--demos`` demos from ``--seed`` on, as a suite's
demo stage does (``msgbench.tasks.recording.get_demos``, cached under $MSGBENCH_CACHE
under the level's demo key), and prints the recorder's success rate: kept demos over
seeds tried. A level stays in the table only where the rate is at least ``KEEP`` (0.85:
a scene the expert fails may still be solvable, and the calibration band for the policy
ends at 0.7, below it); a recorder that gives up (fewer than n successes in 3 n seeds)
counts as a failed level.
"""

from __future__ import annotations

import argparse
import json
import re
import time

from msgbench.suite.plan import task_spec
from msgbench.suite.schema import TaskEntry
from msgbench.tasks.levels import LEVELS, task_levels
from msgbench.tasks.recording import get_demos

KEEP = 0.85


def measure(task: str, level: str, n: int, seed: int) -> dict:
    spec = task_spec(TaskEntry(name=task, level=level))
    t0 = time.perf_counter()
    try:
        meta = get_demos(spec, n, seed).meta
        kept, tried = len(meta["seeds"]), len(meta["tried"])
        failed = sorted(set(meta["tried"]) - set(meta["seeds"]))
    except RuntimeError as e:  # fewer than n successes in 3 n seeds
        m = re.search(r"only (\d+) of \d+ demos succeeded in (\d+) seeds", str(e))
        kept, tried = (int(m.group(1)), int(m.group(2))) if m else (0, 3 * n)
        failed = None
    rate = kept / tried if tried else 0.0
    return dict(task=task, level=level, options=spec.variation, kept=kept, tried=tried, rate=rate,
                failed_seeds=failed, ok=kept >= n and rate >= KEEP, seconds=time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tasks", nargs="*", help="task names (default: every task with levels)")
    parser.add_argument("--levels", nargs="*", help="only these levels")
    parser.add_argument("--demos", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args()
    rows = []
    print(f"{'task':<18} {'level':<8} {'kept/tried':>10} {'rate':>5} {'s':>6}  options; failed seeds")
    for task in args.tasks or list(LEVELS):
        for level in task_levels(task):
            if args.levels and level not in args.levels:
                continue
            r = measure(task, level, args.demos, args.seed)
            rows.append(r)
            print(f"{task:<18} {level:<8} {r['kept']:>4}/{r['tried']:<5} {r['rate']:>5.2f} {r['seconds']:>6.0f}  "
                  f"{r['options']}; {r['failed_seeds']}{'' if r['ok'] else '  FAILS'}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
