"""The floors beside the estimate (run.floor), the lower-bound wording of a partial
estimate, provisional rates, and ``validate --measure`` on a tiny suite."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from msgbench.policy.flow import STEPS
from msgbench.policy.network import NetConfig
from msgbench.policy.stream import StreamConfig
from msgbench.run import floor, rates
from msgbench.run.status import work_left
from msgbench.suite.loader import load_suite

SMOKE = "suites/smoke.yaml"  # 2 tasks, 5 demos, 1 seed, 4 methods, 10 episodes, 800 steps of net32x64
TRAIN_CLASS = "net32x64 h16 batch128"


def _write(cache, data):
    cache.mkdir(parents=True, exist_ok=True)
    (cache / "rates.json").write_text(json.dumps(data))


def _full_rates(suite):
    classes = {rates.policy_class(m, suite.model) for m in suite.methods}
    return dict(
        env_steps_per_s={"PickCube": 200.0, "StackCube": 100.0},
        steps_per_episode={"PickCube": 80.0, "StackCube": 120.0},
        episode_other_s={"PickCube": 0.2, "StackCube": 0.1},
        demo_s={"PickCube": 2.0, "StackCube": 3.0},
        train_step_s={TRAIN_CLASS: 0.01},
        policy={c: {"10": 0.5} for c in classes},
        raw_env_steps_per_s={"PickCube": 400.0, "StackCube": 250.0},
        demo_skill_steps={"PickCube": [30.0, 40.0], "StackCube": [50.0, 60.0]},
        train_gflops_per_s={TRAIN_CLASS: 20.0},
    )


# ---------------------------------------------------------------- FLOP counting
def test_counted_flops_scale_with_the_batch_and_the_width():
    cfg = StreamConfig(net=NetConfig(down_dims=(32, 64)))
    one, two = floor.train_step_flops(cfg, 64), floor.train_step_flops(cfg, 128)
    assert one > 0
    assert two == pytest.approx(2 * one, rel=0.01)  # every counted op is linear in the batch
    wide = floor.train_step_flops(StreamConfig(net=NetConfig(down_dims=(64, 128))), 64)
    assert 3 * one < wide < 4 * one  # convolutions are quadratic in the width; the heads' MLP is not
    # what the FLOPs depend on: not the prior or the frame rule; the condition's width does
    assert floor.train_step_flops(StreamConfig(net=cfg.net, frame_rule="every_chunk"), 64) == one
    assert floor.train_step_flops(StreamConfig(net=cfg.net, condition=False), 64) < one


# ---------------------------------------------------------------- the floor arithmetic
def test_floors_add_up_the_bare_work_and_the_ratios_divide_by_them(tmp_path):
    suite = load_suite(SMOKE)
    cache = tmp_path / "cache"
    measured = _full_rates(suite)
    _write(cache, measured)
    work = work_left(suite, tmp_path / "results", cache=cache, workers=2)
    est = work["estimate"]
    assert est["missing"] == [] and est["floor_missing"] == [] and not est["lower_bound"]
    # demos: 5 demos a task of the demo's steps at the raw env rate
    demos = (5 * 70 / 400 + 5 * 110 / 250) / 2
    assert est["floors"]["demos"] == pytest.approx(demos)
    assert est["ratios"]["demos"] == pytest.approx(est["stages"]["demos"] / demos)
    # training: counted FLOPs of a step x 800 steps at 20 GFLOP/s, per stream
    flops = floor.train_step_flops(StreamConfig(net=NetConfig(down_dims=(32, 64))), 128)
    training = work["streams_to_train"] * flops * 800 / 20e9 / 2
    assert est["floors"]["training"] == pytest.approx(training)
    assert est["ratios"]["training"] == pytest.approx(est["stages"]["training"] / est["floors"]["training"])
    # evaluation: 4 cells a task of 10 episodes x steps at the raw env rate; the policy is not in it
    evaluation = 4 * (10 * 80 / 400 + 10 * 120 / 250) / 2
    assert est["floors"]["evaluation"] == pytest.approx(evaluation)
    assert est["ratios"]["evaluation"] == pytest.approx(est["stages"]["evaluation"] / evaluation)
    assert est["ratios"]["evaluation"] > 400 / 200  # the loop's env rate and the policy calls on top
    env = 4 * (10 * 80 / 200 + 10 * 120 / 100) / 2  # the evaluation's estimate: env steps in the loop ...
    assert est["evaluation_parts"]["env"] == pytest.approx(env)
    other = 4 * (10 * 0.2 + 10 * 0.1) / 2  # ... the episodes' resets and records ...
    assert est["evaluation_parts"]["other"] == pytest.approx(other)
    assert est["evaluation_parts"]["policy"] == pytest.approx(est["stages"]["evaluation"] - env - other)  # ... calls
    assert est["floor_s"] == pytest.approx(sum(est["floors"].values()))
    assert est["ratio"] == pytest.approx(est["seconds"] / est["floor_s"])
    lines = rates.describe(est)
    assert lines[0].startswith("  estimate on this machine: ") and "at least" not in lines[0]
    assert "with 2 workers" in lines[0]
    assert any(line.split()[:1] == ["evaluation"] and f"{est['ratios']['evaluation']:.1f}x" in line
               for line in lines)


@pytest.mark.parametrize("workers", [1, 2, 3, 8])
def test_the_floor_divides_over_the_workers_as_the_estimate_does(tmp_path, workers):
    suite = load_suite(SMOKE)
    cache = tmp_path / "cache"
    _write(cache, _full_rates(suite))
    one = work_left(suite, tmp_path / "results", cache=cache, workers=1)["estimate"]
    est = work_left(suite, tmp_path / "results", cache=cache, workers=workers)["estimate"]
    assert est["workers"] == workers
    for stage in rates.STAGES:
        assert est["stages"][stage] == pytest.approx(one["stages"][stage] / workers)
        assert est["floors"][stage] == pytest.approx(one["floors"][stage] / workers)
        assert est["ratios"][stage] == pytest.approx(one["ratios"][stage])  # the ratio holds on any workers


def test_a_missing_floor_rate_leaves_the_estimate_whole_and_names_the_rate(tmp_path):
    suite = load_suite(SMOKE)
    cache = tmp_path / "cache"
    measured = _full_rates(suite)
    del measured["raw_env_steps_per_s"]["StackCube"], measured["train_gflops_per_s"]
    _write(cache, measured)
    est = work_left(suite, tmp_path / "results", cache=cache, workers=2)["estimate"]
    assert est["missing"] == [] and not est["lower_bound"]
    assert est["floor_missing"] == ["bare training step GFLOP/s for net32x64 h16 batch128",
                                    "raw env steps/s for StackCube"]
    assert est["floors"]["training"] is None and est["ratios"]["training"] is None
    assert est["floors"]["evaluation"] == pytest.approx(4 * 10 * 80 / 400 / 2)  # PickCube's cells alone
    # the ratio compares the same cells: PickCube's estimate over PickCube's floor
    pick = 10 * 80 / 200 + 10 * 0.5 + 10 * 0.2  # env steps, calls, the rest of its episodes
    assert est["ratios"]["evaluation"] == pytest.approx(pick / (10 * 80 / 400))
    text = "\n".join(rates.describe(est))
    assert "floor rates not measured yet" in text and "raw env steps/s for StackCube" in text


# ---------------------------------------------------------------- a partial estimate
def test_a_partial_estimate_reads_as_a_lower_bound_and_names_what_it_leaves_out(tmp_path):
    suite = load_suite(SMOKE)
    cache = tmp_path / "cache"
    measured = _full_rates(suite)
    del measured["train_step_s"], measured["env_steps_per_s"]["StackCube"]
    del measured["policy"][f"ensemble K8 ode{STEPS} net32x64"]
    _write(cache, measured)
    work = work_left(suite, tmp_path / "results", cache=cache, workers=2)
    est = work["estimate"]
    assert est["lower_bound"]
    assert est["left_out"] == [f"training of {work['streams_to_train']} streams",
                               "evaluation of 5 cells (env rates of 1 task, 1 policy class)"]
    head = rates.describe(est)[0]
    assert "estimate on this machine: at least " in head
    assert f"with 2 workers (leaves out: training of {work['streams_to_train']} streams; evaluation of 5 cells " \
           "(env rates of 1 task, 1 policy class))" in head
    # the seconds it has: PickCube's three cells of measured classes, and the demos
    pick = 10 * 80 / 200 + 10 * 0.5 + 10 * 0.2  # env steps, calls, the rest of its episodes
    assert est["seconds"] == pytest.approx((5 * 2.0 + 5 * 3.0) / 2 + 3 * pick / 2)
    assert rates.headline(est) == head.strip()
    stage_lines = {line.split()[0]: line for line in rates.describe(est)[1:5] if line.startswith("    ")}
    assert "at least" in stage_lines["evaluation"] and "?" in stage_lines["training"]
    assert "at least" not in stage_lines["demos"]


def test_an_estimate_with_nothing_measured_says_so(tmp_path):
    suite = load_suite(SMOKE)
    est = work_left(suite, tmp_path / "results", cache=tmp_path / "empty", workers=2)["estimate"]
    assert est["lower_bound"] and est["seconds"] == 0
    head = rates.headline(est)
    assert head.startswith("estimate on this machine: unknown") and "leaves out: demo recording of 2 tasks" in head
    assert "policy classes" in head


def test_epoch_budgets_take_their_steps_from_the_measured_demo_steps(tmp_path):
    suite = load_suite(SMOKE)
    suite = suite.model_copy(update={"train": suite.train.model_copy(update={"epochs": 10.0})})
    cache = tmp_path / "cache"
    measured = _full_rates(suite)
    del measured["demo_skill_steps"]
    _write(cache, measured)
    est = work_left(suite, tmp_path / "results", cache=cache, workers=1)["estimate"]
    assert "training steps of epoch budgets (known once their demos are recorded)" in est["missing"]
    assert est["lower_bound"]
    measured["demo_skill_steps"] = {"PickCube": [30.0, 40.0], "StackCube": [50.0, 60.0]}
    _write(cache, measured)
    work = work_left(suite, tmp_path / "results", cache=cache, workers=1)
    est = work["estimate"]
    assert est["missing"] == [] and not est["lower_bound"]
    assert any("epoch-budget streams" in n for n in est["notes"])
    # each stream: ceil(10 epochs x 5 demos x its skill's steps / batch 128) steps of 0.01 s
    expected = 0.0
    for job in {j.id: j for c in make_cells(suite) for s in c.streams for j in s}.values():
        per_skill = measured["demo_skill_steps"][job.demos.task.name][job.choice.skill]
        expected += -(-10 * 5 * per_skill // 128) * 0.01
    assert est["stages"]["training"] == pytest.approx(expected)


def make_cells(suite):
    from msgbench.suite.plan import make_plan

    return make_plan(suite).cells


def test_skill_steps_count_a_demo_set_mean_steps_per_skill():
    demos = [SimpleNamespace(skill=np.array([0, 0, 0, 1, 1])), SimpleNamespace(skill=np.array([0, 1, 1, 1]))]
    assert rates.skill_steps(demos, 2) == [2.0, 2.5]


# ---------------------------------------------------------------- provisional rates
def test_a_provisional_rate_is_replaced_by_the_first_measurement_then_averaged(tmp_path):
    cache = tmp_path / "cache"
    path = ("env_steps_per_s", "PickCube")
    rates.update_rates({path: 100.0, ("policy", "single ode5 net32x64", "30"): 0.2}, cache,
                       notes={path: "validate --measure: 48 steps"})
    stored = rates.load_rates(cache)
    assert stored[rates.PROVISIONAL] == {"env_steps_per_s/PickCube": "validate --measure: 48 steps"}
    assert stored["policy"]["single ode5 net32x64"] == {"30": 0.2}
    rates.update_rates({path: 300.0}, cache)  # a run's measurement: replaces the provisional one
    stored = rates.load_rates(cache)
    assert stored["env_steps_per_s"]["PickCube"] == 300.0 and rates.PROVISIONAL not in stored
    rates.update_rates({path: 100.0}, cache)  # and from then on, the exponential mean
    assert rates.load_rates(cache)["env_steps_per_s"]["PickCube"] == pytest.approx(rates.KEEP * 100 + 0.5 * 300)


def test_steps_per_episode_at_a_budget_marked_as_an_upper_bound_is_noted(tmp_path):
    suite = load_suite(SMOKE)
    cache = tmp_path / "cache"
    _write(cache, dict(_full_rates(suite), provisional={
        "steps_per_episode/PickCube": f"{rates.UPPER_BOUND}: the step budget, 100"}))
    est = work_left(suite, tmp_path / "results", cache=cache, workers=2)["estimate"]
    assert est["notes"] == ["steps per episode of PickCube at the step budget: an upper bound "
                            "(episodes stop at their first success)"]
    assert any(line.startswith("  note: steps per episode of PickCube") for line in rates.describe(est))


# ---------------------------------------------------------------- validate --measure
TINY = """\
name: tiny
tasks: [PickCube]
demos: [3]
seeds: [0]
methods:
  - object_frame
  - msg:ensemble:exponential
train: {steps: 50}
model: {down_dims: [32, 64]}
eval: {episodes: 2}
"""


@pytest.mark.slow
@pytest.mark.sim
def test_validate_measure_fills_every_missing_rate(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from msgbench.cli import app

    cache = tmp_path / "cache"
    monkeypatch.setenv("MSGBENCH_CACHE", str(cache))
    suite = tmp_path / "tiny.yaml"
    suite.write_text(TINY)
    args = ["validate", str(suite), "--json", "--workers", "1", "--results", str(tmp_path / "results")]
    before = json.loads(CliRunner().invoke(app, args).stdout)
    assert before["lower_bound"] and before["not_measured"] and before["estimate_s"] == 0
    result = CliRunner().invoke(app, [*args, "--measure"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert out["not_measured"] == [] and out["floor_not_measured"] == [] and not out["lower_bound"]
    assert out["estimate_s"] > 0 and out["floor_s"] > 0
    assert all(out["floors_s"][s] > 0 and out["ratios"][s] > 0 for s in ("demos", "training", "evaluation"))
    measured = {m["rate"] for m in out["measured"]}
    assert {"demo_s/PickCube", "raw_env_steps_per_s/PickCube", "env_steps_per_s/PickCube", "episode_other_s/PickCube",
            "steps_per_episode/PickCube", "train_step_s/net32x64 h16 batch128",
            "train_gflops_per_s/net32x64 h16 batch128", f"policy/single ode{STEPS} net32x64/2",
            f"policy/ensemble K1 ode{STEPS} net32x64/2"} <= measured
    stored = rates.load_rates(cache)
    assert set(stored[rates.PROVISIONAL]) == measured  # every value it stored is marked
    assert stored["steps_per_episode"]["PickCube"] == 100  # the budget: episodes run to it
    assert not (cache / "demos").exists()  # its demos were recorded in a temporary folder
    again = CliRunner().invoke(app, [*args, "--measure"])  # nothing left to measure
    assert json.loads(again.stdout)["measured"] == []


@pytest.mark.slow
@pytest.mark.sim
def test_a_recorded_demo_set_gives_its_steps_per_skill(pick_demos, tmp_path):
    import shutil

    from msgbench.suite.plan import DemoJob
    from msgbench.suite.schema import TaskEntry

    job = DemoJob(TaskEntry(name="PickCube"), 3, 0)
    cache = tmp_path / "cache"
    shutil.copytree(pick_demos.path, job.path(cache))  # as the driver stores it, before the rate
    rates.update_demo_rate(job, 6.0, cache)
    stored = rates.load_rates(cache)
    assert stored["demo_s"]["PickCube"] == 2.0
    steps = stored["demo_skill_steps"]["PickCube"]
    assert len(steps) == 2 and sum(steps) == pytest.approx(np.mean([len(d.actions) for d in pick_demos.demos]))


# ---------------------------------------------------------------- busy neighbours
def test_busy_neighbours_run_for_the_block_and_end_with_it():
    """validate --measure times a worker's rates beside the run's other workers, busy: the
    processes are running bare steps once the block starts (each has done one) and are gone
    after it."""
    import multiprocessing as mp
    import time

    import psutil

    cfg = StreamConfig(net=NetConfig(down_dims=(32, 64)))
    with floor.busy_neighbours(2, cfg, batch=8):
        procs = [psutil.Process(p.pid) for p in mp.active_children()]
        assert len(procs) == 2
        before = [sum(p.cpu_times()[:2]) for p in procs]
        time.sleep(1.0)
        busy = [sum(p.cpu_times()[:2]) - b for p, b in zip(procs, before)]
        assert min(busy) > 0.2, busy  # each computes, not waits (on a machine this shares with others too)
    assert mp.active_children() == []
    with floor.busy_neighbours(0):  # one worker: nothing beside it
        assert mp.active_children() == []
