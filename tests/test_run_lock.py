"""One writer per results folder: a second `msgbench run` into a held folder exits 2 naming
the holder, a killed holder blocks nothing, and readers (status, report) never need the lock.
The holder is always another process; `msgbench run` is one too, status and report run in
this process (tests/conftest.py's ``msgbench_cli``)."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from msgbench.run.lock import LOCK_NAME, LockHeld, RunLock, holder

REPO = Path(__file__).resolve().parents[1]
MSGBENCH = [sys.executable, "-m", "msgbench"]
HOLD = """\
import sys, time
from msgbench.run.lock import RunLock
lock = RunLock(sys.argv[1]).acquire(command="a test holder")
print("held", flush=True)
time.sleep(300)
"""


def _env(cache: Path) -> dict:
    return {**os.environ, "MSGBENCH_CACHE": str(cache), "RAY_USAGE_STATS_ENABLED": "0"}


def _end(proc: subprocess.Popen, group: bool = False) -> None:
    """SIGKILL the process we started; with ``group``, everything in the session it was started
    in (its local Ray), which outlives it."""
    try:
        if group:
            os.killpg(proc.pid, signal.SIGKILL)
        else:
            proc.kill()
    except ProcessLookupError:
        pass
    proc.wait(timeout=60)


@pytest.fixture
def held(tmp_path):
    """results/ci held by another process, as a running `msgbench run` holds it."""
    folder = tmp_path / "results" / "ci"
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        yield dict(proc=proc, folder=folder, results=folder.parent)
    finally:
        _end(proc)


def test_a_second_lock_is_refused_naming_the_holder_and_free_again_after_release(tmp_path):
    first = RunLock(tmp_path / "s").acquire(command="msgbench run suites/s.yaml")
    assert holder(tmp_path / "s")["pid"] == os.getpid()
    with pytest.raises(LockHeld) as e:
        RunLock(tmp_path / "s").acquire()  # another open of the file: refused as another process is
    msg = str(e.value)
    assert f"pid {os.getpid()} on {socket.gethostname()}, started " in msg
    assert str(tmp_path / "s") in msg and "(msgbench run suites/s.yaml)" in msg and f"kill -INT {os.getpid()}" in msg
    first.release()
    assert holder(tmp_path / "s") is None and (tmp_path / "s" / LOCK_NAME).read_text() == ""
    with RunLock(tmp_path / "s") as again:
        assert again.held
    assert holder(tmp_path / "missing") is None  # never run: no lock file, nobody writing


def test_a_holder_killed_with_sigkill_leaves_the_file_and_blocks_nothing(held):
    folder, proc = held["folder"], held["proc"]
    with pytest.raises(LockHeld):
        RunLock(folder).acquire()
    assert holder(folder)["pid"] == proc.pid
    proc.kill()
    proc.wait(timeout=30)
    lock_file = folder / LOCK_NAME
    assert json.loads(lock_file.read_text())["pid"] == proc.pid  # the dead run's record is still there
    assert holder(folder) is None  # but nobody holds the lock
    with RunLock(folder).acquire(command="next") as lock:
        assert lock.held and holder(folder)["pid"] == os.getpid()


def test_a_second_msgbench_run_into_a_held_folder_exits_2_at_once(held, tmp_path):
    t0 = time.monotonic()
    proc = subprocess.Popen([*MSGBENCH, "run", "suites/ci.yaml", "--results", str(held["results"]), "--no-progress"],
                            cwd=REPO, env=_env(tmp_path / "cache"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=120)
    finally:  # should it run (the lock not taken), stop it and its Ray
        _end(proc, group=True)
    seconds = time.monotonic() - t0
    assert proc.returncode == 2, out + err
    assert f"pid {held['proc'].pid} on {socket.gethostname()}" in err and "(a test holder)" in err
    assert str(held["folder"]) in err and "Traceback" not in err
    assert seconds < 60  # a guard: it stops before any work, not after a run's minutes
    assert sorted(p.name for p in held["folder"].iterdir()) == [LOCK_NAME]  # nothing written, nothing logged


def test_status_and_report_read_a_held_folder(held, tmp_path, msgbench_cli):
    # status and report in this process; the holder is another process
    env = {"MSGBENCH_CACHE": str(tmp_path / "cache")}
    status = msgbench_cli("status", "suites/ci.yaml", "--results", held["results"], env=env)
    assert status.exit_code == 0, status.output
    assert f"running now: pid {held['proc'].pid} on {socket.gethostname()}" in status.stdout
    report = msgbench_cli("report", "suites/ci.yaml", "--results", held["results"], "--out", tmp_path / "reports",
                          env=env)
    assert report.exit_code == 0, report.output
    assert (tmp_path / "reports" / "ci.md").is_file()
    assert holder(held["folder"])["pid"] == held["proc"].pid  # still the holder's


@pytest.mark.slow
@pytest.mark.sim
def test_two_real_runs_of_one_suite_never_write_together(tmp_path):
    results, cache = tmp_path / "results", tmp_path / "cache"
    first = subprocess.Popen([*MSGBENCH, "run", "suites/ci.yaml", "--results", str(results), "--no-progress"],
                             cwd=REPO, env=_env(cache), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
    try:
        deadline = time.time() + 120
        while (holder(results / "ci") or {}).get("pid") != first.pid:
            assert first.poll() is None and time.time() < deadline, "the first run did not take the lock"
            time.sleep(0.2)
        second = subprocess.run([*MSGBENCH, "run", "suites/ci.yaml", "--results", str(results), "--no-progress"],
                                cwd=REPO, env=_env(cache), capture_output=True, text=True, timeout=120)
        assert second.returncode == 2, second.stdout + second.stderr
        assert f"pid {first.pid} on {socket.gethostname()}" in second.stderr
    finally:
        _end(first, group=True)
    events = results / "ci" / "events.jsonl"
    runs = {json.loads(line)["run"] for line in events.read_text().splitlines()} if events.is_file() else set()
    assert len(runs) <= 1  # only the first run logged anything
    with RunLock(results / "ci"):  # the killed run blocks nothing
        pass
