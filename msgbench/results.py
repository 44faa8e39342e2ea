"""The results folder of a suite, and what is read back from it (the run writes it:
:mod:`msgbench.run.results`).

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
from pathlib import Path
from typing import TYPE_CHECKING, Any

from msgbench.checksum import ChecksumError, verify_folder
from msgbench.tasks.levels import DEFAULT as DEFAULT_LEVEL

if TYPE_CHECKING:  # annotations only: reading results needs no plan code
    from msgbench.suite.plan import Plan

DONE, FAILED, MISSING, CORRUPT = "done", "failed", "missing", "corrupt"
RETRY_EVENT = "retry"
EVENTS_NAME = "events.jsonl"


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


def read_events(suite_dir: Path) -> list[dict[str, Any]]:
    path = Path(suite_dir) / EVENTS_NAME
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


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
    # a key is a configuration; its label is named by today's defaults (a cell run when
    # eta=0.003 was not the default is labelled "+eta=0.003"; now it is the plain label)
    labels = {c.key: c.method.label() for c in plan.cells} if plan else {}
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
                rec["command"] = prov.get("command")
                rec["method"] = labels.get(rec["key"], rec.get("method"))
                if keys is None or rec["key"] in keys:
                    rows.append(rec)
                    seen.add(rec["key"])
                break
    for cell in plan.cells if plan else []:
        if cell.key not in seen:
            rows.append(dict(cell.describe(), status=MISSING))
    cols = ["task", "level", "demos", "seed", "method", "variation", "frame_source", "kind", "composer", "weighting",
            "particles", "status",
            "episodes", "successes", "success", "ci95", "successes_at_end", "success_at_end", "mean_steps",
            "eval_seconds", "key", "error",
            "commit", "dirty", "command"]
    df = pd.DataFrame(rows)
    for c in cols:
        if c not in df:
            df[c] = None
    df["variation"] = df["variation"].fillna("default")  # cells written before variations existed
    df["level"] = df["level"].fillna(DEFAULT_LEVEL)  # ... and before task levels
    if "frames" in df:  # cells described before frame_source had its name
        df["frame_source"] = df["frame_source"].fillna(df.pop("frames"))
    df["frame_source"] = df["frame_source"].fillna("sim")
    return df[cols + [c for c in ("options",) if c in df]]
