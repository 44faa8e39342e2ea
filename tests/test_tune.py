"""benchmarks/tune.py tunes on validation seeds only, and groups a grid by what it tunes."""

import sys
from pathlib import Path

import pytest

from msgbench.suite import load_suite
from tests.benchmark_scripts import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


def _tune_module():
    return load_benchmark("tune")


def test_tune_refuses_the_evaluation_seeds(monkeypatch, capsys):
    # the script's main() in this process; should it not refuse, it stops where it would run the suite
    tune = _tune_module()

    def run_plan(*args, **kwargs):
        raise AssertionError("tune.py went on to run a suite on the evaluation seeds")

    monkeypatch.setattr(tune, "run_plan", run_plan)
    monkeypatch.setattr(sys, "argv", [str(ROOT / "benchmarks" / "tune.py"), str(ROOT / "suites" / "smoke.yaml")])
    monkeypatch.chdir(ROOT)
    with pytest.raises(SystemExit) as e:
        tune.main()
    status, stderr = e.value.code, capsys.readouterr().err
    if isinstance(status, str):  # sys.exit(message): Python prints the message to stderr and exits 1
        status, stderr = 1, stderr + status + "\n"
    assert status not in (0, None)
    assert "smoke.yaml: eval.split is 'test'" in stderr and "validation seeds only" in stderr


def test_the_tuning_grid_groups_by_the_options_it_tunes():
    suite = load_suite(ROOT / "suites" / "tune.yaml")
    assert suite.eval.split == "val"
    groups = _tune_module().grid_groups(list(suite.methods))
    # eta x mcmc_steps x steps (MCMC); steps (flow); particles; steps (ensemble); steps (a single stream)
    assert [len(g) for g in groups] == [16, 3, 3, 2, 2]
    assert all(m.startswith("msg:mcmc:exponential") for m in groups[0])
    assert all(m.startswith("object_frame") for m in groups[-1])
    assert all(len(set(g)) == len(g) for g in groups)


def _cells(method: str, task: str, once: int, at_end: int | None, episodes: int = 20) -> dict:
    return dict(method=method, task=task, status="done", successes=once, successes_at_end=at_end, episodes=episodes)


def test_the_score_counts_success_at_the_end_as_much_as_success_once():
    import pandas as pd

    # "a" reaches every goal and holds few; "b" reaches fewer and holds them all
    table = pd.DataFrame([_cells("a", "T1", 20, 6), _cells("a", "T2", 18, 10),
                          _cells("b", "T1", 18, 18), _cells("b", "T2", 16, 16)])
    table["options"] = [dict(eta=0.03, steps=10, prior="pose")] * 2 + [dict(eta=0.003, steps=10, prior="pose")] * 2
    rows, best = _tune_module().summarise(table, [["a", "b"]], ["T1", "T2"])
    a, b = rows
    assert a["mean"] == pytest.approx(0.95) and a["mean_at_end"] == pytest.approx(0.4)
    assert a["score"] == pytest.approx(0.675) and b["score"] == pytest.approx(0.85)
    assert a["tasks"]["T1"]["success_at_end"] == 0.3
    assert a["options"] == dict(eta=0.03, steps=10) and b["options"] == dict(eta=0.003, steps=10)
    assert best == [dict(group=["a", "b"], best="b", score=pytest.approx(0.85), mean=pytest.approx(0.85),
                         mean_at_end=pytest.approx(0.85))]


def test_without_success_at_the_end_the_score_is_success_once():
    import pandas as pd

    table = pd.DataFrame([_cells("a", "T1", 10, None), _cells("b", "T1", 12, None)])
    rows, best = _tune_module().summarise(table, [["a", "b"]], ["T1"])
    assert [r["score"] for r in rows] == [0.5, 0.6] and best[0]["best"] == "b"


def test_the_corrector_grid_tunes_eta_alone_on_validation_seeds():
    suite = load_suite(ROOT / "suites" / "tune_corrector.yaml")
    assert suite.eval.split == "val"
    assert [len(g) for g in _tune_module().grid_groups(list(suite.methods))] == [3]
