"""How smooth the composed chunks and the arm are, from a run's recorded traces (a diagnostic, not a test).

    python benchmarks/chunk_smoothness.py main [--results results] [--tail 30]

A policy can reach a goal and fail to hold it: ManiSkill's PickCube, for example, asks for
a static robot as well as the cube at the goal. This reads every traced episode of a suite's
cells (``traces/*.npz``) and prints, per cell (its method, task, key and commit), the mean size of the composed
chunks' second difference (mm per waypoint: white noise in a chunk shows here) and the
end-effector's mean speed over the episode's last ``--tail`` control steps (mm per step),
beside the cell's success once and at the end. Nothing is simulated or sampled here.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from msgbench.provenance import short
from msgbench.results import DONE, cell_dir, collect_table


def trace_stats(path: Path, tail: int) -> tuple[float, float]:
    """(mean chunk second difference, mean EE speed over the last ``tail`` steps), in mm."""
    z = np.load(path, allow_pickle=False)
    chunks = z["composed"][..., :3]  # (calls, T, 3) world positions
    second = np.linalg.norm(np.diff(chunks, 2, axis=1), axis=-1).mean()
    ee = z["trajectory"][-(tail + 1):, :3]
    speed = np.linalg.norm(np.diff(ee, axis=0), axis=-1).mean()
    return 1000 * float(second), 1000 * float(speed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("suite", help="the suite's name (its folder under --results)")
    parser.add_argument("--results", type=Path, default=Path("results"))
    parser.add_argument("--tail", type=int, default=30, help="control steps at the episode's end")
    args = parser.parse_args()
    suite_dir = args.results / args.suite
    table = collect_table(suite_dir)  # every cell of the folder, checksums verified, with its commit
    rows = []
    for c in table[table["status"] == DONE].itertuples():  # one row a cell: a method at several options
        stats = [trace_stats(p, args.tail) for p in sorted((cell_dir(suite_dir, c.key) / "traces").glob("*.npz"))]
        if stats:
            end = float("nan") if pd.isna(c.successes_at_end) else c.successes_at_end / c.episodes
            rows.append((c.task, c.method, c.key[:8], short(c.commit, c.dirty), stats, c.successes / c.episodes, end))
    if not rows:
        raise SystemExit(f"error: no finished cells with traces under {suite_dir}")
    print(f"{'task':<18} {'method':<34} {'cell':<8} {'commit':<13} {'traces':>6} {'chunk 2nd diff mm':>17}"
          f" {'EE speed mm/step':>16} {'once':>6} {'at end':>6}")
    for task, method, key, commit, stats, once, end in sorted(rows, key=lambda r: r[:4]):
        second, speed = np.mean(stats, axis=0)
        print(f"{task:<18} {method:<34} {key:<8} {commit:<13} {len(stats):>6} {second:>17.1f} {speed:>16.2f}"
              f" {once:>6.2f} {end:>6.2f}")


if __name__ == "__main__":
    main()
