"""Ray speed-up of a suite: ``--workers 2`` against ``--workers 1``, side by side in one run
(not a test).

    python benchmarks/ray_speedup.py [--suite suites/smoke.yaml] [--configs 1x2 1x1 2x1]

A configuration is WORKERSxTHREADS (torch threads per worker). Each runs the whole suite
from nothing (its own empty cache and results folder): demos, training and evaluation.
The comparison is fair: one worker may use every core's torch threads (1x2), and the
one-thread single worker (1x1) is measured too. Prints one JSON line per configuration,
then each one's speed-up over the first.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run(suite: str, workers: int, threads: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="msgbench-speedup-") as tmp:
        env = {**os.environ, "MSGBENCH_CACHE": f"{tmp}/cache", "MSGBENCH_NODE_CACHE": f"{tmp}/node",
               "RAY_USAGE_STATS_ENABLED": "0"}
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "msgbench.cli", "run", suite, "--workers", str(workers),
                               "--threads", str(threads),
                               "--results", f"{tmp}/results", "--no-progress"], cwd=REPO, env=env,
                              capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(f"--workers {workers} failed:\n{proc.stdout}\n{proc.stderr}")
        name = next(Path(tmp, "results").iterdir())
        events = [json.loads(x) for x in (name / "events.jsonl").read_text().splitlines()]
    start = next(e for e in events if e["event"] == "run_start")
    return dict(workers=workers, threads=start["threads"], cpus=os.cpu_count(), wall_s=round(wall, 1),
                streams=sum(e["event"] == "stream_trained" for e in events),
                cells=sum(e["event"] == "cell_done" for e in events))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="suites/smoke.yaml")
    parser.add_argument("--configs", nargs="+", default=["1x2", "1x1", "2x1"], help="WORKERSxTHREADS")
    args = parser.parse_args()
    rows = []
    for c in args.configs:
        w, t = (int(x) for x in c.split("x"))
        rows.append(run(args.suite, w, t))
        print(json.dumps(rows[-1]), flush=True)
    base = rows[0]
    for r in rows[1:]:
        print(f"{r['workers']}x{r['threads']} vs {base['workers']}x{base['threads']}: "
              f"{base['wall_s'] / r['wall_s']:.2f}x")


if __name__ == "__main__":
    main()
