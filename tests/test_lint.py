"""The linter and the import contracts, run with the tests so that ``make test`` (CI) checks them.

Both read their configuration from pyproject.toml: ``[tool.ruff]`` and ``[tool.importlinter]``
(the allowed imports between msgbench's parts; docs/design.md, DESIGN notes).
"""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_ruff_finds_nothing():
    proc = _run(sys.executable, "-m", "ruff", "check", "--no-cache", ".")
    assert proc.returncode == 0, f"ruff check . (fix with `ruff check --fix .`):\n{proc.stdout}{proc.stderr}"


def test_import_contracts_hold():
    lint_imports = Path(sys.executable).with_name("lint-imports")  # the console script of this environment
    proc = _run(str(lint_imports), "--no-cache")
    assert proc.returncode == 0, f"lint-imports:\n{proc.stdout}{proc.stderr}"
