"""Early stopping on a held-out chunk error: the checks leave training as it was, the
rule that stops is the one the patience benchmark replays, and a suite's streams are
keyed, planned and refused as its options say."""

import json

import pytest
import torch

from msgbench.data.dataset import stream_samples
from msgbench.data.demos import HELD_OUT_SEED
from msgbench.policy.chunk_error import chunk_errors, held_out_error
from msgbench.policy.network import NetConfig
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import EARLY_STOP_PATIENCE, TrainConfig, train_stream
from msgbench.suite import load_suite
from msgbench.suite.loader import SuiteError
from msgbench.suite.plan import make_plan
from tests.benchmark_scripts import load_benchmark

CFG = StreamConfig(net=NetConfig(kind="mlp"))


@pytest.fixture(scope="module")
def samples(pick_demos):
    """Training samples of two demos and held-out samples of the third (PickCube's grasp)."""
    demos = pick_demos.demos
    return (stream_samples(demos[:2], 0, "cube", CFG.horizon), stream_samples(demos[2:], 0, "cube", CFG.horizon))


def _train(samples, **kw):
    held_out, on_check = kw.pop("held_out", None), kw.pop("on_check", None)
    return train_stream(samples, CFG, TrainConfig(batch=32, **kw), frame="cube", skill=0, task="PickCube",
                        held_out=held_out, on_check=on_check)


def test_checks_leave_the_weights_as_training_without_them(samples):
    train, held = samples
    plain = _train(train, steps=60)
    curve = []
    checked = _train(train, steps=60, check_every=25, held_out=held, on_check=lambda s, e, m: curve.append(s))
    assert all(torch.equal(a, b) for a, b in zip(plain.state_dict().values(), checked.state_dict().values()))
    assert curve == [25, 50, 60]  # every check_every steps and at the last
    assert plain.fit_record.steps == 60 and plain.fit_record.best_step is None
    assert checked.fit_record.best_step in curve


def test_the_held_out_error_is_the_chunk_error_in_one_number(samples, pick_demos):
    train, held = samples
    model = _train(train, steps=30)
    e = chunk_errors(model, pick_demos.demos[2:], 0, steps=10)
    assert held_out_error(model, held) == pytest.approx(float(e.pos.mean()) + 0.1 * float(e.rot.mean()))


def test_a_stopped_training_is_the_rule_the_benchmark_replays(samples):
    """Patience 20 stops where ``stop_at`` says on the curve of a full run, and returns
    the full run's weights of the best check before it."""
    train, held = samples
    es = load_benchmark("early_stop")
    curve, states = [], {}

    def keep(step, error, ema):
        curve.append((step, error))
        states[step] = {k: v.clone() for k, v in ema.state_dict().items()}

    _train(train, steps=150, check_every=10, held_out=held, on_check=keep)
    for patience, delta in ((10, 0.0), (20, 0.0), (40, 0.0), (1000, 0.0), (20, 0.02), (30, 0.1)):
        stopped = _train(train, steps=150, check_every=10, patience=patience, min_delta=delta, held_out=held)
        steps, best = es.stop_at(curve, patience, 150, delta)
        assert (stopped.fit_record.steps, stopped.fit_record.best_step) == (steps, best), (patience, delta)
        assert all(torch.equal(stopped.state_dict()[k], v) for k, v in states[best].items())
        assert stopped.fit_record.held_out_error == dict(curve)[best]


def test_stop_at_stops_a_patience_past_the_best_check():
    es = load_benchmark("early_stop")
    curve = [(100, 5.0), (200, 4.0), (300, 4.5), (400, 4.1), (500, 3.9), (600, 4.0), (700, 4.2)]
    assert es.stop_at(curve, 100, 700) == (300, 200)
    assert es.stop_at(curve, 200, 700) == (400, 200)
    assert es.stop_at(curve, 300, 700) == (700, 500)  # the budget ends it
    assert es.stop_at(curve, 300, 700, 0.05) == (500, 200)  # 3.9 is not 5% under 4.0
    assert es.stop_at(curve, 1000, 700) == (700, 500)


def test_patience_without_held_out_demos_is_refused(samples):
    with pytest.raises(ValueError, match="needs held-out samples"):
        _train(samples[0], steps=10, patience=5)
    with pytest.raises(ValueError, match="patience and check_every"):
        TrainConfig(patience=0)
    with pytest.raises(ValueError, match="min_delta"):
        TrainConfig(patience=5, min_delta=1.0)


def test_full_budget_training_options_key_as_before():
    """Keys of streams trained before early stopping existed stay valid."""
    assert set(TrainConfig().to_dict()) == {"steps", "batch", "lr", "weight_decay", "warmup", "ema", "seed",
                                            "progress_weight", "logvar_weight", "rotation_weight", "schedule"}
    on = TrainConfig(patience=300, check_every=50, min_delta=0.02).to_dict()
    assert (on["patience"], on["check_every"], on["min_delta"]) == (300, 50, 0.02)


SUITE = """name: es
tasks: [PickCube]
demos: [5]
seeds: [0]
methods: [object_frame, msg:ensemble:exponential]
"""


def _plan(tmp_path, extra: str = ""):
    path = tmp_path / "es.yaml"
    path.write_text(SUITE + extra)
    return make_plan(load_suite(path))


def test_early_stop_plans_one_held_out_set_per_task_and_keys_its_streams(tmp_path):
    full = _plan(tmp_path)
    on = _plan(tmp_path, "train: {early_stop: true}\n")
    tuned = _plan(tmp_path, "train: {early_stop: {patience: 301}}\n")
    off = _plan(tmp_path, "train: {early_stop: false}\n")
    assert set(off.stream_jobs) == set(full.stream_jobs) and set(off.demo_jobs) == set(full.demo_jobs)
    held = [j for j in on.demo_jobs.values() if j.seed == HELD_OUT_SEED]
    assert len(on.demo_jobs) == 2 and len(held) == 1 and held[0].n == on.suite.train.early_stop.held_out
    assert all(j.held_out == held[0] and j.train.patience == EARLY_STOP_PATIENCE for j in on.stream_jobs.values())
    assert {j.demo_keys for j in on.stream_jobs.values()} == {(full.cells[0].demos.key, held[0].key)}
    for plan in (on, tuned):  # the rule and its patience are in every stream and cell key
        assert set(plan.stream_jobs).isdisjoint(full.stream_jobs)
        assert {c.key for c in plan.cells}.isdisjoint({c.key for c in full.cells})
    assert set(on.stream_jobs).isdisjoint(tuned.stream_jobs)
    job = next(iter(on.stream_jobs.values()))
    assert job.path() != next(iter(full.stream_jobs.values())).path()


def test_held_out_seeds_that_meet_the_demo_seeds_are_refused(tmp_path):
    with pytest.raises(SuiteError, match=r"train\.early_stop\.held_out.*overlaps the demos' seeds"):
        _plan(tmp_path, f"demo_seed: {HELD_OUT_SEED - 5}\ntrain: {{early_stop: true}}\n")
    with pytest.raises(SuiteError, match="patience"):
        _plan(tmp_path, "train: {early_stop: {patience: 0}}\n")


def test_the_summary_pairs_each_rule_with_the_full_budget(capsys):
    es = load_benchmark("early_stop")
    full = [1] * 14 + [0] * 6
    curve = [[100, 3.0], [200, 2.0], [300, 1.99], [400, 1.98]]

    def row(task, wins):
        return dict(task=task, budget=400, full=full, curves=[dict(skill=0, frame="obj", curve=curve)],
                    rules={"100:0.02": dict(steps=[300], kept=[200], success=wins)})

    es.summarise([row("A", [0] * 20), row("B", full)])
    out = capsys.readouterr().out
    assert "100:0.02" in out and "outside a task's interval" in out  # A lost every episode
    es.summarise([row("A", full)])
    assert "+0.00 [+0.00, +0.00]; inside every task's interval" in capsys.readouterr().out
    assert es.rule_stops(row("A", full), (100, 0.02)) == [(300, 200)]  # 1.99 is not 2% under 2.0
    assert es.rule_stops(row("A", full), (100, 0.0)) == [(400, 400)]
    es.print_rules([row("A", full)], [(100, 0.02)])
    assert "25%" in capsys.readouterr().out  # 100 of 400 steps saved
    with pytest.raises(Exception, match="PATIENCE:MIN_DELTA"):
        es.parse_rule("300")
    json.dumps(row("A", full))  # the rows are what --out holds
