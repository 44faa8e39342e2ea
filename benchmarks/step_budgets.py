"""Each task's step budget against its expert's demo lengths (not a test).

    python benchmarks/step_budgets.py [--demos 10] [--seed 0]

Records (or reuses) the demo set the suites train on and prints, per task, the budget
(``TaskSpec.max_episode_steps``), the shortest, median and longest demo, and the budget
over the longest demo. The budgets sit near 1.5x the longest demo: room for a policy
slower than its expert, not so much that a wandering policy's late success counts.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from msgbench.tasks.recording import get_demos
from msgbench.tasks.registry import all_tasks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("| task | step budget | expert demo steps (min / median / max) | budget / longest |")
    print("|---|---|---|---|")
    for name, spec in all_tasks().items():
        lengths = [len(d.skill) for d in get_demos(spec, args.demos, args.seed).demos]
        print(f"| {name} | {spec.max_episode_steps} | {min(lengths)} / {int(np.median(lengths))} / {max(lengths)} "
              f"| {spec.max_episode_steps / max(lengths):.2f} |", flush=True)


if __name__ == "__main__":
    main()
