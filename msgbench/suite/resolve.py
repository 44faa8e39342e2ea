"""Find a suite from what the user typed: a YAML path, a name under suites/, or a results folder."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from msgbench.suite.loader import SuiteError, load_suite, select_tasks

if TYPE_CHECKING:
    from msgbench.suite.schema import Suite

SUITES_DIR = Path("suites")


def suite_files() -> list[Path]:
    return sorted(SUITES_DIR.glob("*.yaml"))


def find_suite(arg: str, results: Path = Path("results"), overrides: dict[str, Any] | None = None,
               prefer_run: bool = False) -> Suite:
    """``arg`` is a suite file, a suite name in suites/, or the name of a results folder
    (whose suite.json the last run wrote, with its command-line subset). ``prefer_run``
    takes that snapshot first, so a report describes what was run."""
    path = Path(arg)
    snapshot = results / path.stem / "suite.json"
    if prefer_run and snapshot.is_file() and not overrides:
        return read_snapshot(snapshot)
    if path.suffix in (".yaml", ".yml") or path.is_file():
        return load_suite(path, overrides)
    if (SUITES_DIR / f"{arg}.yaml").is_file():
        return load_suite(SUITES_DIR / f"{arg}.yaml", overrides)
    if snapshot.is_file():
        return read_snapshot(snapshot, overrides)
    known = ", ".join(p.stem for p in suite_files()) or "none"
    raise SuiteError(f"{arg}: no such suite file, no suites/{arg}.yaml and no {snapshot}; "
                     f"suites here: {known}")


def read_snapshot(path: Path, overrides: dict[str, Any] | None = None) -> Suite:
    """The suite a run wrote to ``suite.json`` (its ``provenance`` record set aside). The
    machine checks (``physx_cuda`` needs CUDA) are skipped: the run may have been elsewhere."""
    from msgbench.suite.schema import EVAL_RENAMED, RENAMED, Suite

    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        data.pop("provenance", None)
        # a run before a rename wrote the old names
        for section, renamed in [*((m, RENAMED) for m in data.get("methods", [])), (data.get("eval"), EVAL_RENAMED)]:
            for old, new in renamed.items():
                if isinstance(section, dict) and old in section:
                    section[new] = section.pop(old)
        overrides = dict(overrides or {})
        if "tasks" in overrides:
            overrides["tasks"] = select_tasks(data.get("tasks"), overrides["tasks"])
        data.update(overrides)
        return Suite.model_validate(data, context={"check_machine": False})
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, ValidationError) as e:
        raise SuiteError(f"{path}: not a readable suite snapshot ({e}); run the suite again to rewrite it") from None


def snapshot_provenance(path: Path) -> dict[str, Any]:
    """The ``provenance`` record of a run's ``suite.json`` ({} if it has none)."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8")).get("provenance") or {}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
