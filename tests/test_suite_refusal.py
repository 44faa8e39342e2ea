"""A malformed suite is refused before the schema (and torch) is imported, and a run's
snapshot written under old option names still reads."""

import json
import subprocess
import sys
from pathlib import Path

from msgbench.suite.resolve import read_snapshot

REPO = Path(__file__).resolve().parents[1]
BOMB = "name: t\na: &a [x,x,x,x,x,x,x,x,x]\n" + "".join(
    f"{b}: &{b} [{', '.join([f'*{a}'] * 9)}]\n" for a, b in zip("abcdefgh", "bcdefghi"))


def test_an_alias_bomb_is_refused_without_importing_torch(tmp_path):
    path = tmp_path / "bomb.yaml"
    path.write_text(BOMB)
    probe = ("import atexit, sys\n"
             "atexit.register(lambda: print('torch' in sys.modules, file=sys.stderr))\n"
             f"sys.argv = ['msgbench', 'validate', {str(path)!r}]\n"
             "from msgbench.cli import app\napp()\n")
    proc = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and str(path) in proc.stderr and "expands to more than" in proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == "False"  # torch was never imported


def test_a_snapshot_with_old_option_names_reads_with_the_new_ones(tmp_path):
    snap = tmp_path / "suite.json"
    snap.write_text(json.dumps(dict(name="old", tasks=["PickCube"], demos=[3],
                                    methods=[{"baseline": "object_frame", "frames": "sift"}],
                                    eval={"frames": "every_chunk"}, provenance={})))
    suite = read_snapshot(snap)
    assert suite.methods[0].frame_source == "sift" and suite.eval.frame_rule == "every_chunk"
