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


def test_vulkan_check_fails_with_fix_when_icd_file_is_missing(tmp_path, monkeypatch):
    # The Vulkan check alone: the full doctor would also rerun the ManiSkill and Ray probes,
    # which the test above already covers through the CLI.
    from msgbench.doctor import check_vulkan

    missing = tmp_path / "no_such_icd.json"
    monkeypatch.setenv("VK_ICD_FILENAMES", str(missing))
    result = check_vulkan()
    assert not result.ok, result
    assert f"VK_ICD_FILENAMES points at a missing file: {missing}" in result.fix
    assert "lvp_icd.json" in result.fix
