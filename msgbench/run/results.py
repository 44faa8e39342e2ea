"""The results folder of a suite, and what is read back from it.

    results/<suite>/suite.json             the validated suite of the last run
    results/<suite>/events.jsonl           what each run did: demos recorded, streams trained, cells
    results/<suite>/cells/<key>/spec.json  the cell's options
                           metrics.json    written last: its presence marks the cell done
                           episodes.parquet  per episode: seed, success, steps, wall time
                           traces/*.rrd    Rerun recordings, where the suite asks for them
                           failed.json     instead of metrics, for a cell that failed
                           SHA256SUMS      every other file's SHA-256, checked by every read
    results/<suite>/table.parquet          one row per cell

``suite.json`` and each ``metrics.json`` hold a ``provenance`` record (commit, dirty tree,
package versions, code versions, machine, wall times; :mod:`msgbench.provenance`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from msgbench.checksum import ChecksumError, seal, verify_folder
from msgbench.report.stats import wilson_interval
from msgbench.run.artefacts import write_folder
from msgbench.suite.plan import Cell, Plan

DONE, FAILED, MISSING, CORRUPT = "done", "failed", "missing", "corrupt"


def cell_dir(suite_dir: Path, key: str) -> Path:
    return Path(suite_dir) / "cells" / key


def cell_status(suite_dir: Path, key: str) -> str:
    """done, failed or missing; corrupt for a cell folder whose files differ from its
    SHA256SUMS (never counted as done: ``msgbench run`` redoes it)."""
    d = cell_dir(suite_dir, key)
    if not (d / "metrics.json").is_file():
        return FAILED if (d / "failed.json").is_file() else MISSING
    try:
        verify_cell(suite_dir, key)
    except ChecksumError:
        return CORRUPT
    return DONE


def verify_cell(suite_dir: Path, key: str, suite: str | None = None) -> None:
    """Check a cell's folder (metrics, episodes, traces) against its SHA256SUMS.

    Raises:
        ChecksumError: naming the damaged file, and that ``msgbench run`` redoes the cell.
    """
    name = suite or Path(suite_dir).name
    verify_folder(cell_dir(suite_dir, key),
                  f"`msgbench run {name}` (with the same options) evaluates the cell again and replaces it")


def metrics(cell: Cell, rows: list[dict[str, Any]], seconds: float) -> dict[str, Any]:
    """Success once (the headline) and, where the episodes ran to their budget, success at
    the end, each with a Wilson interval."""
    wins, n = sum(r["success"] for r in rows), len(rows)
    lo, hi = wilson_interval(wins, n)
    out = dict(cell.describe(), status=DONE, episodes=n, successes=wins, success=wins / n if n else 0.0,
               ci95=[lo, hi], mean_steps=sum(r["steps"] for r in rows) / max(n, 1), eval_seconds=seconds,
               streams=[[s.id for s in skill] for skill in cell.streams])
    ends = [r.get("success_at_end") for r in rows]
    if n and all(e is not None for e in ends):
        at_end = sum(map(bool, ends))
        out.update(successes_at_end=at_end, success_at_end=at_end / n, ci95_at_end=list(wilson_interval(at_end, n)))
    return out


def write_cell(suite_dir: Path, cell: Cell, result: dict[str, Any], seconds: float,
               provenance: dict[str, Any] | None = None) -> dict[str, Any]:
    """The cell's folder, written atomically with its metrics and SHA256SUMS.
    ``provenance``: what produced it (the driver's record, with the worker's machine)."""
    from msgbench.run.stages import episodes_parquet

    m = metrics(cell, result["episodes"], seconds)
    if provenance is not None:
        m["provenance"] = provenance
    files = {"spec.json": json.dumps(cell.describe(), indent=2).encode(),
             "episodes.parquet": episodes_parquet(result["episodes"]),
             "metrics.json": json.dumps(m, indent=2).encode()}
    files.update({f"traces/{name}": blob for name, blob in result.get("traces", {}).items()})
    write_folder(seal(files), cell_dir(suite_dir, cell.key))
    return m


def write_failure(suite_dir: Path, cell: Cell, stage: str, error: str) -> None:
    rec = dict(cell.describe(), status=FAILED, stage=stage, error=error, time=time.time())
    write_folder(seal({"spec.json": json.dumps(cell.describe(), indent=2).encode(),
                       "failed.json": json.dumps(rec, indent=2).encode()}), cell_dir(suite_dir, cell.key))


class EventLog:
    """Append-only record of what a run did; tests read it to check sharing and resume."""

    def __init__(self, suite_dir: Path, run_id: str):
        self.path = Path(suite_dir) / "events.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.run_id = run_id

    def __call__(self, event: str, key: str, **extra: Any) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(dict(run=self.run_id, time=time.time(), event=event, key=key, **extra)) + "\n")


def read_events(suite_dir: Path) -> list[dict[str, Any]]:
    path = Path(suite_dir) / "events.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


RETRY_EVENT = "retry"


def retry_counts(suite_dir: Path) -> dict[str, int]:
    """Retried tasks in the suite's event log, by kind (demos, streams, cells), over every run."""
    out: dict[str, int] = {}
    for e in read_events(suite_dir):
        if e["event"] == RETRY_EVENT:
            out[e["kind"]] = out.get(e["kind"], 0) + 1
    return out


def collect_table(suite_dir: Path, plan: Plan | None = None, verify: bool = True):
    """One row per cell of the folder (and, given the plan, a 'missing' row for each cell
    not yet run). Works on a partial run. ``verify``: check each cell folder read against
    its SHA256SUMS first (ChecksumError names a damaged file)."""
    import pandas as pd

    rows, seen = [], set()
    keys = {c.key for c in plan.cells} if plan else None
    for d in sorted((Path(suite_dir) / "cells").glob("*/")):
        if keys is not None and d.name not in keys:
            continue  # another configuration's cell (older code versions, other options)
        for name in ("metrics.json", "failed.json"):
            if (d / name).is_file():
                if verify:
                    verify_cell(suite_dir, d.name, plan.suite.name if plan else None)
                rec = json.loads((d / name).read_text())
                prov = rec.pop("provenance", None) or {}
                # the worker's checkout ran the episodes; the driver's stands in where it had none
                worker = (prov.get("worker") or {}).get("git") or {}
                git = worker if worker.get("commit") else prov.get("git") or {}
                rec["commit"], rec["dirty"] = git.get("commit"), git.get("dirty")
                if keys is None or rec["key"] in keys:
                    rows.append(rec)
                    seen.add(rec["key"])
                break
    for cell in plan.cells if plan else []:
        if cell.key not in seen:
            rows.append(dict(cell.describe(), status=MISSING))
    cols = ["task", "demos", "seed", "method", "variation", "frames", "kind", "composer", "weighting",
            "particles", "status",
            "episodes", "successes", "success", "ci95", "success_at_end", "mean_steps", "eval_seconds", "key", "error",
            "commit", "dirty"]
    df = pd.DataFrame(rows)
    for c in cols:
        if c not in df:
            df[c] = None
    df["variation"] = df["variation"].fillna("default")  # cells written before variations existed
    df["frames"] = df["frames"].fillna("sim")
    return df[cols + [c for c in ("options",) if c in df]]
