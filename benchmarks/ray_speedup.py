"""Ray speed-up of a suite: ``--workers 2`` against ``--workers 1``, side by side in one run
(not a test).

    python benchmarks/ray_speedup.py [--suite suites/smoke.yaml] [--workers 1 2]

Each configuration runs the whole suite from nothing (its own empty cache and results
folder): demos, training and evaluation. The comparison is fair: with W workers on C
cores each worker uses C // W torch threads, so one worker may use every core.
Prints one JSON line per configuration, then the ratios.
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


def run(suite: str, workers: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="msgbench-speedup-") as tmp:
        env = {**os.environ, "MSGBENCH_CACHE": f"{tmp}/cache", "MSGBENCH_NODE_CACHE": f"{tmp}/node",
               "RAY_USAGE_STATS_ENABLED": "0"}
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "msgbench.cli", "run", suite, "--workers", str(workers),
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
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    rows = []
    for w in args.workers:
        rows.append(run(args.suite, w))
        print(json.dumps(rows[-1]), flush=True)
    base = rows[0]["wall_s"]
    for r in rows[1:]:
        print(f"speed-up --workers {r['workers']} vs --workers {rows[0]['workers']}: {base / r['wall_s']:.2f}x")


if __name__ == "__main__":
    main()
