"""`msgbench doctor` on this machine: it passes, and a broken Vulkan set-up fails with its fix."""

import os
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.sim]


def _doctor(env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "msgbench.cli", "doctor"],
        capture_output=True, text=True, env=env, timeout=300,
    )


def test_doctor_passes_here():
    proc = _doctor(dict(os.environ, COLUMNS="200"))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "FAIL" not in proc.stdout
    assert proc.stdout.count("PASS") == 4


def test_doctor_fails_with_fix_when_icd_file_is_missing(tmp_path):
    missing = tmp_path / "no_such_icd.json"
    proc = _doctor(dict(os.environ, COLUMNS="300", VK_ICD_FILENAMES=str(missing)))
    assert proc.returncode == 1, proc.stdout + proc.stderr
    out = " ".join(proc.stdout.split())  # undo the table's wrapping
    assert "FAIL" in out
    assert "VK_ICD_FILENAMES points at a missing file" in out
    assert "lvp_icd.json" in out
