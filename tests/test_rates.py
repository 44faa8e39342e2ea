"""The cost estimate: measured rates in, seconds and the missing rates out (no simulator)."""

import json

import pytest

from msgbench.policy.flow import STEPS
from msgbench.run import rates
from msgbench.run.status import work_left
from msgbench.suite.loader import load_suite
from msgbench.suite.plan import make_plan

SMOKE = "suites/smoke.yaml"


def _write(cache, data):
    cache.mkdir(parents=True, exist_ok=True)
    (cache / "rates.json").write_text(json.dumps(data))


def test_estimate_adds_up_the_measured_rates(tmp_path):
    suite = load_suite(SMOKE)  # 2 tasks, 5 demos, 1 seed, 4 methods, 10 episodes, 800 steps
    model = suite.model
    classes = {rates.policy_class(m, model) for m in suite.methods}
    assert classes == {f"single ode{STEPS} net32x64", f"ensemble K1 ode{STEPS} net32x64",
                       f"ensemble K8 ode{STEPS} net32x64"}
    measured = dict(
        env_steps_per_s={"PickCube": 200.0, "StackCube": 100.0},
        steps_per_episode={"PickCube": 80.0, "StackCube": 120.0},
        episode_other_s={"PickCube": 0.2, "StackCube": 0.1},
        demo_s={"PickCube": 2.0, "StackCube": 3.0},
        train_step_s={"net32x64 h16 batch128": 0.01},
        policy={c: {"10": 0.5} for c in classes},
    )
    cache = tmp_path / "cache"
    _write(cache, measured)
    work = work_left(suite, tmp_path / "results", cache=cache, workers=2)
    est = work["estimate"]
    assert est["missing"] == []
    assert est["stages"]["demos"] == pytest.approx((5 * 2.0 + 5 * 3.0) / 2)
    assert est["stages"]["training"] == pytest.approx(work["streams_to_train"] * 800 * 0.01 / 2)
    # per cell: 10 episodes x steps / env rate, one batch of 10 x ceil(steps / 8) calls of 0.5 s,
    # and 10 episodes' seconds beside them
    per_task = {"PickCube": 10 * 80 / 200 + 10 * 0.5 + 10 * 0.2, "StackCube": 10 * 120 / 100 + 15 * 0.5 + 10 * 0.1}
    assert est["stages"]["evaluation"] == pytest.approx(4 * sum(per_task.values()) / 2)
    assert est["seconds"] == pytest.approx(sum(est["stages"].values()))
    # serial episodes: ten calls of one row each, from the per-row cost at the nearest batch
    serial = work_left(suite.model_copy(update={"eval": suite.eval.model_copy(update={"batch": 1})}),
                       tmp_path / "results", cache=cache, workers=2)["estimate"]
    per_task_serial = {"PickCube": 10 * 80 / 200 + 10 * 10 * 0.05 + 10 * 0.2,
                       "StackCube": 10 * 120 / 100 + 10 * 15 * 0.05 + 10 * 0.1}
    assert serial["stages"]["evaluation"] == pytest.approx(4 * sum(per_task_serial.values()) / 2)


def test_rates_not_measured_are_named_not_guessed(tmp_path):
    suite = load_suite(SMOKE)
    cache = tmp_path / "cache"
    _write(cache, dict(env_steps_per_s={"PickCube": 200.0}))
    est = work_left(suite, tmp_path / "results", cache=cache, workers=2)["estimate"]
    assert "env steps/s for StackCube" in est["missing"]
    assert "env steps/s for PickCube" not in est["missing"]
    assert f"policy seconds per call for 'ensemble K8 ode{STEPS} net32x64'" in est["missing"]
    assert "training seconds per step for net32x64 h16 batch128" in est["missing"]
    assert est["stages"]["evaluation"] == 0.0  # no cell has all its rates
    lines = rates.describe(est)
    assert any("not measured yet" in line for line in lines)


def test_a_damaged_rates_file_counts_as_empty_and_is_rewritten(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "rates.json").write_text("{not json")
    assert rates.load_rates(cache) == {}
    suite = load_suite(SMOKE)

    class Job:  # what update_demo_rate reads of a DemoJob
        task, n = suite.tasks[0], 5

    rates.update_demo_rate(Job, 10.0, cache)
    rates.update_demo_rate(Job, 20.0, cache)
    assert rates.load_rates(cache)["demo_s"]["PickCube"] == pytest.approx(0.5 * 4.0 + 0.5 * 2.0)


def test_a_job_on_a_shared_core_is_named_with_the_time_it_would_take_alone(tmp_path):
    """A job that got half its core (CPU seconds half its wall seconds) stores that share;
    the estimate keeps its measured wall rates and names the same work on cores of its own."""
    assert rates.core_share(dict(cpu_seconds=5.0, seconds=10.0, threads=1)) == pytest.approx(0.5)
    assert rates.core_share(dict(cpu_seconds=12.0, seconds=10.0, threads=2)) == pytest.approx(0.6)
    assert rates.core_share(dict(cpu_seconds=11.0, seconds=10.0, threads=1)) == 1.0  # timer granularity
    assert rates.core_share(dict(seconds=10.0, threads=1)) is None  # a job from before the share was kept

    suite = load_suite(SMOKE)
    job = next(iter(make_plan(suite).stream_jobs.values()))
    cache = tmp_path / "cache"
    _write(cache, dict(train_step_s={"net32x64 h16 batch128": 0.01}))
    rates.update_train_rate(job, dict(steps=800, seconds=16.0, cpu_seconds=8.0, threads=1), cache)
    stored = rates.load_rates(cache)
    assert stored[rates.CORE_SHARE] == {"training": 0.5}
    assert stored["train_step_s"]["net32x64 h16 batch128"] == pytest.approx(0.5 * 0.01 + 0.5 * 0.02)
    est = work_left(suite, tmp_path / "results", cache=cache, workers=2)["estimate"]
    assert est["core_share"]["training"] == 0.5
    assert est["own_cores_s"] == pytest.approx(0.5 * est["stages"]["training"])
    note = [line for line in rates.describe(est) if "share of their cores" in line]
    assert len(note) == 1 and "training 50 %" in note[0] and rates.duration(est["own_cores_s"]) in note[0]
    # a full share says nothing
    rates.update_train_rate(job, dict(steps=800, seconds=8.0, cpu_seconds=8.0, threads=1), cache)
    rates.update_train_rate(job, dict(steps=800, seconds=8.0, cpu_seconds=8.0, threads=1), cache)
    est = work_left(suite, tmp_path / "results", cache=cache, workers=2)["estimate"]
    assert est["core_share"]["training"] == pytest.approx(0.875)
    assert not any("share of their cores" in line for line in rates.describe(est))


def test_a_resumed_stream_times_the_steps_it_ran(tmp_path):
    """A stream resumed at step 600 of 800 ran 200 steps in its job's seconds."""
    job = next(iter(make_plan(load_suite(SMOKE)).stream_jobs.values()))
    cache = tmp_path / "cache"
    rates.update_train_rate(job, dict(steps=800, resumed_at=600, seconds=4.0, cpu_seconds=4.0, threads=1), cache)
    assert rates.load_rates(cache)["train_step_s"] == {"net32x64 h16 batch128": pytest.approx(0.02)}
    rates.update_train_rate(job, dict(steps=800, resumed_at=800, seconds=1.0, cpu_seconds=1.0, threads=1), cache)
    assert rates.load_rates(cache)["train_step_s"] == {"net32x64 h16 batch128": pytest.approx(0.02)}
