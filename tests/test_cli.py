import subprocess
import sys

import pytest

from msgbench.compose.config import MCMC_STEPS


def test_help_lists_commands():
    proc = subprocess.run(
        [sys.executable, "-m", "msgbench.cli", "--help"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0
    assert "doctor" in proc.stdout


def test_import_is_cheap():
    # Importing msgbench and its CLI must not pull in the simulator, Ray, Rerun or viser.
    code = (
        "import sys, msgbench, msgbench.cli, msgbench.geometry;"
        "heavy = [m for m in ('mani_skill', 'sapien', 'ray', 'rerun', 'viser') if m in sys.modules];"
        "print(','.join(heavy))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == ""


@pytest.fixture
def cli(msgbench_cli):
    """The stdout of a `msgbench` command that succeeds (run in this process)."""
    def run(*args):
        result = msgbench_cli(*args)
        assert result.exit_code == 0, result.output
        return result.stdout

    return run


def test_tables_do_not_wrap_through_a_pipe(cli):
    # stdout is not a terminal here, as in a pipe: a row stays on one line, so grep finds the whole row
    rows = [line for line in cli("list", "tasks").splitlines() if "PegInsertionSide" in line]
    assert len(rows) == 1
    assert "PegInsertionSide-v1" in rows[0] and "insert: peg, hole" in rows[0]
    assert all("\x1b[" not in line for line in rows)  # no colour codes in a file


def test_list_commands_print_json(cli):
    import json

    tasks = {t["task"]: t for t in json.loads(cli("list", "tasks", "--json"))}
    peg = tasks["PegInsertionSide"]
    assert peg["env_id"] == "PegInsertionSide-v1" and peg["objects"] == ["peg", "box"]
    assert peg["skills"] == [{"name": "grasp", "stream_frames": ["EE", "peg"]},
                            {"name": "insert", "stream_frames": ["peg", "hole"]}]
    from msgbench.tasks.levels import level_options

    assert list(peg["levels"]) == ["default", "wide", "wider"] and peg["levels"]["default"] == {}
    assert peg["levels"]["wide"] == level_options("PegInsertionSide", "wide")
    methods = json.loads(cli("list", "methods", "--json"))
    assert "object_frame" in methods["baselines"] and "mcmc" in methods["composers"]
    assert "exponential" in methods["weightings"] and methods["options"]["mcmc_steps"] == MCMC_STEPS
    suites = {s["name"]: s for s in json.loads(cli("list", "suites", "--json"))}
    assert suites["ci"]["file"] == "suites/ci.yaml" and suites["ci"]["cells"] == 4 and suites["ci"]["error"] is None


def test_plain_progress_lines():
    from msgbench.run.progress import PlainProgress

    now = [0.0]
    lines = []
    p = PlainProgress(lines.append, dict(demos=1, streams=2, cells=4), done_cells=1, every=60.0,
                      clock=lambda: now[0])
    with p.bar:
        assert lines[-1] == "[     0 s] started: demos 0/1, streams 0/2, cells 1/4, 0 failed; ETA ?"
        now[0] = 30.0
        p.advance("demos")  # no rates, nothing measured: unknown (tests/test_eta.py has the ETA)
        assert lines[-1] == "[    30 s] demos 1/1: demos 1/1, streams 0/2, cells 1/4, 0 failed; ETA ?"
        p.describe({"streams": 2})
        now[0] = 89.0
        p.describe({"streams": 2})
        assert len(lines) == 2  # at most a minute between lines, not more often
        now[0] = 90.0
        p.describe({"streams": 2})
        assert lines[-1].startswith("[    90 s] running: demos 1/1, streams 0/2 (2 running), cells 1/4")
        p.advance("streams")
        assert "streams 1/2 (1 running)" in lines[-1]  # one of the two finished
        p.fail("streams")
        assert "streams 2/2 (1 failed)" in lines[-1] and "1 failed; ETA" in lines[-1]
        for _ in range(3):
            p.advance("cells")
    assert lines[-1] == "[    90 s] finished: demos 1/1, streams 2/2 (1 failed), cells 4/4, 1 failed"


def test_the_recorded_run_command_holds_what_chose_the_cells():
    from msgbench.cli import _run_command

    assert _run_command("suites/main.yaml", None, None, None, None) == "msgbench run suites/main.yaml"
    assert (_run_command("suites/my suite.yaml", ["PickCube,StackCube", "PlugCharger"], ["0"], 30, 8)
            == "msgbench run 'suites/my suite.yaml' --tasks PickCube,StackCube,PlugCharger --seeds 0"
               " --episodes 30 --batch 8")
    assert (_run_command("suites/scaling.yaml", None, ["1"], None, None, ["5", "10,20"])
            == "msgbench run suites/scaling.yaml --demos 5,10,20 --seeds 1")


def test_demos_picks_the_demo_counts_a_command_works_on(tmp_path):
    """--demos, as --seeds, narrows validate/run/status/report to some of the suite's demo
    counts, and refuses what is not an integer."""
    import json

    from typer.testing import CliRunner

    from msgbench.cli import app

    args = ["validate", "suites/scaling.yaml", "--json", "--results", str(tmp_path), "--tasks", "PickCube",
            "--seeds", "0"]
    whole = CliRunner().invoke(app, args)
    some = CliRunner().invoke(app, [*args, "--demos", "5,20"])
    assert whole.exit_code == 0 and some.exit_code == 0, whole.output + some.output
    assert (json.loads(whole.stdout)["cells"], json.loads(some.stdout)["cells"]) == (20, 10)
    bad = CliRunner().invoke(app, ["status", "suites/scaling.yaml", "--demos", "five", "--results", str(tmp_path)])
    assert bad.exit_code == 2 and "--demos takes integers, got five" in bad.output
