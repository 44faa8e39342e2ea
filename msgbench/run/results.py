"""What the run writes into a suite's results folder: each cell's folder (its options,
episodes, traces and metrics, sealed), failed cells, and the event log. The folder's
layout and reading it back: :mod:`msgbench.results`.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import Any

from msgbench.checksum import seal
from msgbench.results import DONE, EVENTS_NAME, FAILED, cell_dir
from msgbench.run.artefacts import write_folder
from msgbench.stats import wilson_interval
from msgbench.suite.plan import Cell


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
        self.path = Path(suite_dir) / EVENTS_NAME
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.run_id = run_id

    def __call__(self, event: str, key: str, **extra: Any) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(dict(run=self.run_id, time=time.time(), event=event, key=key, **extra)) + "\n")


def episodes_parquet(rows: list[dict[str, Any]]) -> bytes:
    """The cell's episode rows as the bytes of ``episodes.parquet``."""
    import pandas as pd

    buf = io.BytesIO()
    pd.DataFrame(rows).to_parquet(buf, index=False)
    return buf.getvalue()
