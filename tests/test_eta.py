"""The run's ETA on a synthetic clock: rates in, jobs started and finished by hand (no Ray,
no simulator, no sleeping)."""

import io
import json
import re

import pytest

from msgbench.run import rates
from msgbench.run.eta import FACTOR_BOUNDS, OVERRUN_LEFT, Eta
from msgbench.run.progress import PlainProgress, format_seconds
from msgbench.suite.loader import load_suite
from msgbench.suite.plan import make_plan

SMOKE = "suites/smoke.yaml"


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def _eta(expected, workers, clock):
    return Eta(dict(expected), workers, clock)


def _eta_seconds(line: str) -> float:
    """The seconds of a plain line's ``ETA 5m 10s`` (``>=`` dropped)."""
    text = line.rsplit("ETA ", 1)[1].removeprefix(">= ")
    m = re.fullmatch(r"(?:(\d+)h )?(?:(\d+)m )?(\d+)s|(\d+)h (\d+)m", text)
    assert m, text
    h, mi, s, h2, m2 = (int(g) if g else 0 for g in m.groups())
    return 3600 * (h + h2) + 60 * (mi + m2) + s


def test_overrunning_jobs_do_not_grow_the_eta():
    """The reported case: demos done, 4 streams running on 4 workers, 4 cells waiting, and the
    streams taking far longer than their rate says. The old ETA (elapsed x jobs left / jobs
    done) added 8 minutes every minute; this one never exceeds its first value."""
    clock = Clock()
    expected = {("streams", f"s{i}"): 300.0 for i in range(4)} | {("cells", f"c{i}"): 60.0 for i in range(4)}
    lines = []
    p = PlainProgress(lines.append, dict(demos=1, streams=4, cells=4), every=60.0, clock=clock,
                      eta=Eta(expected | {("demos", "d"): 30.0}, 4, clock))
    with p.bar:
        p.start("demos", "d")
        clock.now = 30.0
        p.advance("demos", "d")
        for i in range(4):
            p.start("streams", f"s{i}")
        first = p.estimate.remaining().seconds
        assert first == pytest.approx(300 + 60)  # 4 x 300 s on 4 workers, then 4 x 60 s
        seen = [first]
        for minute in range(1, 11):  # nothing finishes for ten minutes
            clock.now = 30.0 + 60 * minute
            p.describe({"streams": 4})
            seen.append(_eta_seconds(lines[-1]))
    assert len(lines) >= 12  # a line every minute
    assert max(seen) <= first  # the bound: never above the first estimate (a factor of 1)
    assert all(b <= a + 1 for a, b in zip(seen, seen[1:]))  # not growing, let alone 8 min a minute
    # late streams stay at a tenth of their expectation, not below zero
    assert seen[-1] == pytest.approx(OVERRUN_LEFT * 300 + 60, abs=1)


def test_the_eta_settles_and_follows_the_measured_speed():
    """Six streams rated 100 s on 2 workers, each taking 200 s (twice as slow as rated)."""
    clock = Clock()
    eta = _eta({("streams", f"s{i}"): 100.0 for i in range(6)}, 2, clock)
    for i in range(6):  # the runner submits them all; two run, four wait
        eta.start("streams", f"s{i}")
    assert eta.remaining().seconds == pytest.approx(300)
    samples = []
    for t in range(10, 200, 10):  # nothing finished yet: counting down to the late floor
        clock.now = float(t)
        samples.append(eta.remaining().seconds)
    assert max(samples) <= 300 and samples == sorted(samples, reverse=True)

    clock.now = 200.0
    rated_rest = _eta({("streams", f"s{i}"): 100.0 for i in range(2, 6)}, 2, clock).remaining().seconds
    eta.finish("streams", "s0")
    eta.finish("streams", "s1")
    # (c) the four left, rated 200 s on 2 workers, now count 400 s: the measured speed
    assert eta.factor("streams") == pytest.approx(2.0)
    assert eta.remaining().seconds == pytest.approx(2 * rated_rest)

    # (b) from here on the ETA only goes down, at every tick and every finished job, to 0
    after = [eta.remaining().seconds]
    ends = {400.0: ["s2", "s3"], 600.0: ["s4", "s5"]}
    for t in range(210, 610, 10):
        clock.now = float(t)
        after.append(eta.remaining().seconds)
        for name in ends.get(clock.now, []):
            before = eta.remaining().seconds
            eta.finish("streams", name)
            assert eta.remaining().seconds <= before
            after.append(eta.remaining().seconds)
    assert all(b <= a + 1e-9 for a, b in zip(after, after[1:]))
    assert after[-1] == 0.0 and eta.remaining().text(format_seconds) == "0s"


def test_the_correction_is_bounded_and_taken_from_the_kind_first():
    clock = Clock()
    eta = _eta({("streams", "s0"): 10.0, ("streams", "s1"): 10.0, ("streams", "big"): 1000.0,
                ("cells", "c0"): 10.0, ("cells", "c1"): 10.0}, 1, clock)
    eta.start("streams", "s0")
    clock.now = 100.0  # ten times its rate: a 10 s job that takes 100 s
    eta.finish("streams", "s0")
    # the factor is held at 4; the 60 s it leaves unexplained count as a fixed cost per stream
    assert eta.correction("streams") == (FACTOR_BOUNDS[1], pytest.approx(60.0))
    assert eta.correction("cells") == (FACTOR_BOUNDS[1], 0.0)  # no cell finished: the streams' ratio
    eta.start("cells", "c0")
    clock.now = 105.0  # cells at half their rate's time
    eta.finish("cells", "c0")
    assert eta.factor("cells") == pytest.approx(0.5)
    # the small stream as measured (100 s), the large one at most 4x its rate (+ the fixed cost)
    assert eta.remaining().stages == pytest.approx(dict(demos=0.0, streams=100.0 + 4060.0, cells=5.0))
    # a failed job measures nothing
    eta.start("cells", "c1")
    clock.now = 1000.0
    eta.finish("cells", "c1", failed=True)
    assert eta.factor("cells") == pytest.approx(0.5)


def test_jobs_without_a_rate_make_the_eta_a_lower_bound():
    clock = Clock()
    eta = _eta({("cells", "rated"): 60.0, ("cells", "new"): None, ("cells", "new2"): None}, 1, clock)
    left = eta.remaining()
    assert left.lower_bound and left.unknown["cells"] == 2
    assert left.text(format_seconds) == ">= 1m 00s"
    lines = []
    p = PlainProgress(lines.append, dict(demos=0, streams=0, cells=3), clock=clock, eta=eta)
    with p.bar:
        assert lines[-1].endswith("; ETA >= 1m 00s")
        p.start("cells", "new")
        clock.now = 90.0
        p.advance("cells", "new")  # a cell without a rate took 90 s: the other counts that
        assert lines[-1].endswith("; ETA 2m 30s")
    # where no job has a rate and none has finished, the ETA is unknown
    assert _eta({("cells", "a"): None}, 1, clock).remaining().text(format_seconds) == "?"


def _smoke(tmp_path):
    suite = load_suite(SMOKE)
    plan = make_plan(suite)
    classes = {rates.policy_class(m, suite.model) for m in suite.methods}
    measured = dict(env_steps_per_s={"PickCube": 200.0, "StackCube": 100.0},
                    steps_per_episode={"PickCube": 80.0, "StackCube": 120.0},
                    episode_other_s={"PickCube": 0.2, "StackCube": 0.1},
                    demo_s={"PickCube": 2.0, "StackCube": 3.0},
                    train_step_s={"net32x64 h16 batch128": 0.01},
                    policy={c: {"10": 0.5} for c in classes})
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "rates.json").write_text(json.dumps(measured))
    return plan, cache


def test_the_runner_facing_api(tmp_path):
    """As run_plan builds it and the driver feeds it: every job's expectation is the cost
    ``validate`` gives it; cached demo sets count nothing; start / advance / fail by ident."""
    plan, cache = _smoke(tmp_path)
    demo_jobs = [plan.demo_jobs[k] for k in sorted(plan.demo_jobs)]
    streams = list(plan.stream_jobs.values())
    table = rates.load_rates(cache)
    clock = Clock()
    eta = Eta.for_run(plan, plan.cells, demo_jobs, streams, table, 2, cache, clock=clock)
    est = rates.estimate(plan, plan.cells, demo_jobs, streams, table, workers=2)
    left = eta.remaining()
    assert not left.lower_bound
    assert left.stages["streams"] == pytest.approx(est["stages"]["training"])
    assert left.stages["cells"] == pytest.approx(est["stages"]["evaluation"])
    assert left.stages["demos"] == pytest.approx(max(est["stages"]["demos"], 5 * 3.0))  # the longest job

    # a demo set already on disk counts nothing (the driver finds it and advances it)
    cached = demo_jobs[0]
    cached.path(cache).mkdir(parents=True)
    (cached.path(cache) / "manifest.json").write_text("{}")
    eta = Eta.for_run(plan, plan.cells, demo_jobs, streams, table, 2, cache, clock=clock)
    assert eta.remaining().stages["demos"] == pytest.approx(5 * rates.load_rates(cache)["demo_s"][
        demo_jobs[1].task.name])

    lines = []
    totals = dict(demos=len(demo_jobs), streams=len(streams), cells=len(plan.cells))
    bar = PlainProgress(lines.append, totals, 0, clock=clock, eta=eta)
    with bar.bar:
        bar.advance("demos", cached.key)  # start_demos: found cached
        bar.start("demos", demo_jobs[1].key)  # _Driver.submit
        clock.now = 15.0
        bar.advance("demos", demo_jobs[1].key)
        for job in streams:
            bar.start("streams", job.id)
        bar.describe({"streams": len(streams)})
        clock.now = 30.0
        bar.fail("streams", streams[0].id)
        bar.fail("cells", plan.cells[0])  # a dependency failure: the cell itself
        first = eta.remaining().seconds
        for job in streams[1:]:
            clock.now += 1.0
            bar.advance("streams", job.id)
        for cell in plan.cells[1:]:
            bar.start("cells", cell)
        assert eta.remaining().seconds < first
        for cell in plan.cells[1:]:
            clock.now += 5.0
            bar.advance("cells", cell)
    assert eta.remaining().seconds == 0.0 and not eta.jobs
    assert "ETA" in lines[-3] and "ETA" not in lines[-2] and "] finished: " in lines[-1]


def test_the_live_display_shows_the_same_eta(tmp_path):
    from rich.console import Console

    from msgbench.run.progress import LiveProgress

    plan, cache = _smoke(tmp_path)
    clock = Clock()
    demo_jobs = list(plan.demo_jobs.values())
    eta = Eta.for_run(plan, plan.cells, demo_jobs, list(plan.stream_jobs.values()), rates.load_rates(cache), 2,
                      cache, clock=clock)
    totals = dict(demos=len(demo_jobs), streams=len(plan.stream_jobs), cells=len(plan.cells))
    bar = LiveProgress(Console(file=io.StringIO()), totals, 0, True, eta)
    bar.start("demos", demo_jobs[0].key)
    bar.describe({"demos": 1})
    left = eta.remaining()
    fields = {t.description.split()[0]: t.fields["eta"] for t in bar.bar.tasks}
    # each row: the time until that stage and those before it are done
    assert fields["cells"] == "0:{:02d}:{:02d}".format(*divmod(round(left.seconds), 60))
    assert fields["demos"] == "0:00:{:02d}".format(round(left.stages["demos"]))
