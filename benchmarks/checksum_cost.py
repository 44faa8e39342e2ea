"""What checksums cost a run (not a test): the time the driver and the workers spent in
``msgbench.checksum`` (sealing on write, verifying on every read, the bytes' reading
included), as the runner measured and logged it, against the run's wall time and the sum
of its tasks' times; then one verification pass over the finished results and cache, the
reads ``msgbench status`` and ``msgbench report`` make.

    MSGBENCH_CACHE=/tmp/c msgbench run suites/smoke.yaml --results /tmp/r   # from an empty cache
    MSGBENCH_CACHE=/tmp/c python benchmarks/checksum_cost.py /tmp/r/smoke

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from msgbench.cache import cache_root
from msgbench.checksum import verify_folder
from msgbench.policy.checkpoint_header import verify_checkpoint
from msgbench.results import read_events


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("suite_dir", type=Path, help="results/<suite> of a finished run")
    args = ap.parse_args()
    events = read_events(args.suite_dir)
    run = events[-1]["run"]
    last = [e for e in events if e["run"] == run]
    end = next(e for e in last if e["event"] == "run_end")
    tasks = [e for e in last if e["event"] in ("demos_recorded", "stream_trained", "cell_done")]
    task_seconds = sum(e["seconds"] for e in tasks)
    driver, workers = end["checksum_seconds"]["driver"], end["checksum_seconds"]["workers"]
    out = dict(run=run, wall_seconds=round(end["seconds"], 1), task_seconds=round(task_seconds, 1),
               tasks=len(tasks), checksum_driver_seconds=round(driver, 3),
               checksum_worker_seconds=round(workers, 3),
               share_of_wall=round((driver + workers) / end["seconds"], 5),
               share_of_task_time=round((driver + workers) / max(task_seconds, 1e-9), 5))
    t0, n_bytes = time.perf_counter(), 0
    for cell in sorted((args.suite_dir / "cells").iterdir()):
        verify_folder(cell, "")
        n_bytes += sum(f.stat().st_size for f in cell.rglob("*") if f.is_file())
    cells_s = time.perf_counter() - t0
    t0, cache_bytes = time.perf_counter(), 0
    root = cache_root()
    for d in sorted((root / "demos").glob("*/*")):
        verify_folder(d, "")
        cache_bytes += sum(f.stat().st_size for f in d.rglob("*") if f.is_file())
    for f in sorted((root / "streams").glob("*/*.safetensors")):
        blob = f.read_bytes()
        verify_checkpoint(blob, f)
        cache_bytes += len(blob)
    cache_s = time.perf_counter() - t0
    out.update(verify_results_seconds=round(cells_s, 3), results_mb=round(n_bytes / 1e6, 2),
               verify_cache_seconds=round(cache_s, 3), cache_mb=round(cache_bytes / 1e6, 2))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
