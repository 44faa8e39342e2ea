import subprocess
import sys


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
