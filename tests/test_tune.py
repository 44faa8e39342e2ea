"""benchmarks/tune.py tunes on validation seeds only, and groups a grid by what it tunes."""

import importlib.util
import subprocess
import sys
from pathlib import Path

from msgbench.suite import load_suite

ROOT = Path(__file__).resolve().parents[1]


def _tune_module():
    spec = importlib.util.spec_from_file_location("tune", ROOT / "benchmarks" / "tune.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_tune_refuses_the_evaluation_seeds():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tune.py"), str(ROOT / "suites" / "smoke.yaml")],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode != 0
    assert "smoke.yaml: eval.split is 'test'" in out.stderr and "validation seeds only" in out.stderr


def test_the_tuning_grid_groups_by_the_options_it_tunes():
    suite = load_suite(ROOT / "suites" / "tune.yaml")
    assert suite.eval.split == "val"
    groups = _tune_module().grid_groups(list(suite.methods))
    # eta x mcmc_steps x steps (MCMC); steps (flow); particles; steps (ensemble); steps (a single stream)
    assert [len(g) for g in groups] == [16, 3, 3, 2, 2]
    assert all(m.startswith("msg:mcmc:exponential") for m in groups[0])
    assert all(m.startswith("object_frame") for m in groups[-1])
    assert all(len(set(g)) == len(g) for g in groups)
