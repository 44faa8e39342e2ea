"""The report's numbers against known answers, on a results folder written through the
runner's own writers with chosen episode outcomes (no simulator: this checks the
tables' arithmetic, marking and layout; the end-to-end run is in test_suite_run)."""

import shutil
import textwrap

import numpy as np
import pytest

from msgbench.report.build import write_report
from msgbench.report.tables import Results, ablation_table, baseline_delta_table, main_table, scaling_data
from msgbench.run.results import write_cell, write_failure
from msgbench.stats import (
    bootstrap_delta_ci,
    bootstrap_mean_ci,
    mover_difference,
    newcombe_interval,
    wilson_interval,
)
from msgbench.suite import load_suite
from msgbench.suite.plan import make_plan

SUITE = """\
name: fake
tasks: [PickCube, OpenDrawer]
demos: [5, 10]
seeds: [0, 1]
methods:
  - object_frame
  - msg:flow:exponential
  - {composer: flow, weighting: exponential, sample_matching: false}
eval: {episodes: 10}
"""


def rate(cell) -> float:
    """The chosen success rate of each cell: known answers for every table."""
    base = {"object_frame": 0.2, "msg:flow:exponential": 0.6,
            "msg:flow:exponential+sample_matching=False": 0.3}[cell.method.label()]
    return (base + 0.1 * cell.seed + (0.1 if cell.n_demos == 10 else 0.0)
            - (0.1 if cell.task.name == "OpenDrawer" else 0))


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    root = tmp_path_factory.mktemp("fake")
    path = root / "fake.yaml"
    path.write_text(textwrap.dedent(SUITE))
    suite = load_suite(path)
    plan = make_plan(suite)
    suite_dir = root / "results" / "fake"
    for i, cell in enumerate(plan.cells):
        if cell.task.name == "OpenDrawer" and cell.method.baseline and cell.seed == 1 and cell.n_demos == 5:
            write_failure(suite_dir, cell, "evaluate", "Traceback ...\nValueError: a real error")
            continue
        if i == len(plan.cells) - 1:
            continue  # one cell never ran: missing
        wins = round(rate(cell) * 10)
        # the episode that succeeded last fails again before its end: one fewer success at the end
        rows = [dict(episode=k, seed=s, success=k < wins, success_at_end=k < wins - 1, steps=50, wall_time=1.0,
                     skill_timeouts=[]) for k, s in enumerate(cell.eval_seeds)]
        write_cell(suite_dir, cell, dict(episodes=rows), 10.0)
    return suite, plan, suite_dir, root


def test_main_table_means_std_and_marks(results):
    suite, plan, suite_dir, _ = results
    r = Results(plan, suite_dir)
    s = r.stat("msg:flow:exponential", ["PickCube"], 5)
    assert s.mean == pytest.approx(0.65) and s.std == pytest.approx(0.05)  # seeds 0.6 and 0.7
    assert s.episodes == 20 and (s.lo, s.hi) == pytest.approx(wilson_interval(13, 20))
    both = r.stat("msg:flow:exponential", ["PickCube", "OpenDrawer"], 5)
    assert both.mean == pytest.approx((0.65 + 0.55) / 2) and both.episodes == 40
    failed = r.stat("object_frame", ["OpenDrawer"], 5)
    assert failed.failed == 1 and failed.episodes == 10 and failed.text().endswith("*")
    at_end = r.stat("msg:flow:exponential", ["PickCube"], 5, metric="success_at_end")
    assert at_end.mean == pytest.approx(0.55) and (at_end.lo, at_end.hi) == pytest.approx(wilson_interval(11, 20))
    with pytest.raises(ValueError, match="unknown metric 'success_once'"):
        r.stat("msg:flow:exponential", ["PickCube"], 5, metric="success_once")
    assert main_table(r, 5, metric="success_at_end").loc["msg:flow:exponential", "PickCube"].startswith("0.55 ± 0.05 [")
    table = main_table(r, 5)
    assert list(table.columns) == ["PickCube", "OpenDrawer", "single-object avg", "multi-object avg", "all tasks"]
    assert table.loc["msg:flow:exponential", "PickCube"].startswith("0.65 ± 0.05 [")


def test_ablation_delta_against_its_base(results):
    suite, plan, suite_dir, _ = results
    r = Results(plan, suite_dir)
    table = ablation_table(r, 10)
    row = table.loc["msg:flow:exponential+sample_matching=False vs msg:flow:exponential"]
    assert row["PickCube"].startswith("-0.30 [")  # 0.45 - 0.75, every seed alike
    lo, hi = (float(x) for x in row["PickCube"].split("[")[1].rstrip("]").split(","))
    assert lo < -0.30 < hi and hi - lo < 0.7  # 20 episodes a side: a wide but bounded interval


def test_msg_against_each_baseline(results):
    suite, plan, suite_dir, _ = results
    table = baseline_delta_table(Results(plan, suite_dir), 10)
    # only the default MSG variant is compared: the sample-matching ablation has its own table
    assert list(table.index) == ["msg:flow:exponential vs object_frame"]
    assert list(table.columns) == ["PickCube", "OpenDrawer", "single-object avg", "multi-object avg", "all tasks"]
    row = table.iloc[0]
    assert row["PickCube"].startswith("+0.40 [")  # 0.75 - 0.35, every seed 0.4 apart
    lo, hi = (float(x) for x in row["PickCube"].split("[")[1].rstrip("]").split(","))
    assert lo < 0.40 < hi


def test_deltas_pair_episodes_on_shared_scenes(results):
    suite, plan, suite_dir, _ = results
    r = Results(plan, suite_dir)
    a, b = "msg:flow:exponential", "object_frame"
    diffs = r.paired_differences(a, b, ["PickCube"], 10)
    # per seed, 10 shared scenes; the first 3 (seed 0) or 4 (seed 1) scenes succeed for both
    assert [len(d) for d in diffs[0]] == [10, 10] and [d.sum() for d in diffs[0]] == [4, 4]
    assert set(np.concatenate(diffs[0])) == {0.0, 1.0}
    text = baseline_delta_table(r, 10).loc[f"{a} vs {b}", "PickCube"]
    lo, hi = (float(x) for x in text.split("[")[1].rstrip("]").split(","))
    _, ulo, uhi = bootstrap_delta_ci(r.groups(a, ["PickCube"], 10), r.groups(b, ["PickCube"], 10))
    assert lo < 0.40 < hi and hi - lo < (uhi - ulo) * 0.9  # pairing removes the shared scene difficulty
    # the object frame's seed-1 cell on OpenDrawer failed: no partner, so no pairing
    assert r.paired_differences(a, b, ["OpenDrawer"], 5) is None


def test_bootstrap_delta_known_answers():
    ones, zeros = [[np.ones(10), np.ones(20)]], [[np.zeros(10)], [np.zeros(5)]]
    assert bootstrap_delta_ci(ones, zeros) == (1.0, 1.0, 1.0)  # no spread: a point
    rng = np.random.default_rng(2)
    a = [[rng.random(200) < 0.7] for _ in range(3)]
    b = [[rng.random(200) < 0.4] for _ in range(3)]
    d, lo, hi = bootstrap_delta_ci(a, b)
    assert d == pytest.approx(bootstrap_mean_ci(a)[0] - bootstrap_mean_ci(b)[0])
    assert lo < d < hi and lo > 0.15 and hi < 0.45  # about 0.3 apart, 600 episodes a side
    neg = bootstrap_delta_ci(b, a)
    assert neg[0] == pytest.approx(-d)
    assert all(np.isnan(bootstrap_delta_ci(a, [])))  # no episodes on one side: no number


def test_newcombe_interval_known_answers():
    # Newcombe (1998), Statistics in Medicine 17, Table II, example (a): 56/70 - 48/80
    lo, hi = newcombe_interval(56, 70, 48, 80)
    assert (lo, hi) == pytest.approx((0.0524, 0.3339), abs=1e-4)
    lo, hi = newcombe_interval(90, 90, 90, 90)  # both perfect: a small but honest interval
    assert lo < 0 < hi and hi == pytest.approx(1 - wilson_interval(90, 90)[0])


def test_mover_difference_known_answer():
    # each side's half-widths combine in quadrature: 0.3 - (0.1 (+) 0.1) and 0.3 + (0.1 (+) 0.1)
    d, lo, hi = mover_difference((0.5, 0.4, 0.6), (0.2, 0.1, 0.3))
    assert (d, lo, hi) == pytest.approx((0.3, 0.3 - 0.1 * np.sqrt(2), 0.3 + 0.1 * np.sqrt(2)))
    # asymmetric intervals: the lower end takes a's lower and b's upper half-width
    d, lo, hi = mover_difference((0.9, 0.6, 1.0), (0.1, 0.0, 0.4))
    assert (lo, hi) == pytest.approx((0.8 - np.hypot(0.3, 0.3), 0.8 + np.hypot(0.1, 0.1)))


def test_scaling_points(results):
    suite, plan, suite_dir, _ = results
    df = scaling_data(Results(plan, suite_dir))
    pick = df[(df["task"] == "PickCube") & (df["method"] == "object_frame")].set_index("demos")
    assert pick.loc[5, "success"] == pytest.approx(0.25) and pick.loc[10, "success"] == pytest.approx(0.35)


def test_report_files(results):
    suite, plan, suite_dir, root = results
    md_path, html_path = write_report(suite, suite_dir, root / "reports")
    md, html = md_path.read_text(), html_path.read_text()
    for section in ("## Methods x tasks (5 demos)", "## Methods x tasks (10 demos)",
                    "## Success at the end (5 demos)", "## Ablation deltas (10 demos)",
                    "## MSG against the baselines (10 demos)",
                    "## Data scaling", "## Failed and missing cells"):
        assert section in md, section
    assert "ValueError: a real error" in md and "missing" in md
    assert (root / "reports" / "fake_files" / "scaling.png").stat().st_size > 5000
    assert html.count("data:image/png;base64,") >= 3


def test_bootstrap_interval_covers_the_mean_and_shrinks():
    rng = np.random.default_rng(1)
    small = [[rng.random(10) < 0.5] for _ in range(2)]
    large = [[rng.random(400) < 0.5] for _ in range(2)]
    m1, lo1, hi1 = bootstrap_mean_ci(small)
    m2, lo2, hi2 = bootstrap_mean_ci(large)
    assert lo1 <= m1 <= hi1 and lo2 <= m2 <= hi2
    assert (hi2 - lo2) < (hi1 - lo1) / 3
    assert abs(m2 - 0.5) < 0.06


SCALING = """\
name: fig7
tasks: [PickCube, StackCube]
demos: [5, 50]
seeds: [0, 1]
methods:
  - {baseline: global, name: global frame}
  - {baseline: object_frame, name: object frame}
  - {composer: ensemble, weighting: exponential, name: MSG ensemble}
eval: {episodes: 20}
"""
# success per (method, demos): MSG at 5 equals the global frame at 50; the object frame
# trails MSG by 0.3 at 5 demos and meets it at 50
SCALING_RATES = {("global frame", 5): 0.1, ("global frame", 50): 0.5, ("object frame", 5): 0.2,
                 ("object frame", 50): 0.7, ("MSG ensemble", 5): 0.5, ("MSG ensemble", 50): 0.7}


def _first_k_succeed(tmp_path, text: str, name: str, wins_of):
    """A suite from ``text`` whose every cell's first ``wins_of(cell)`` scenes succeed:
    (suite, plan, results folder)."""
    path = tmp_path / f"{name}.yaml"
    path.write_text(text)
    suite = load_suite(path)
    plan = make_plan(suite)
    suite_dir = tmp_path / "results" / name
    for cell in plan.cells:
        wins = wins_of(cell)
        rows = [dict(episode=k, seed=s, success=k < wins, success_at_end=k < wins, steps=50, wall_time=1.0,
                     skill_timeouts=[]) for k, s in enumerate(cell.eval_seeds)]
        write_cell(suite_dir, cell, dict(episodes=rows), 10.0)
    return suite, plan, suite_dir


def test_scaling_claims_state_both_paper_claims_with_paired_intervals(tmp_path):
    from msgbench.report.tables import scaling_claims

    suite, plan, suite_dir = _first_k_succeed(tmp_path, SCALING, "fig7",
                                              lambda c: round(SCALING_RATES[(c.method.label(), c.n_demos)] * 20))
    claims = scaling_claims(Results(plan, suite_dir))
    assert (claims.fewest, claims.most) == (5, 50)
    row = claims.against_global.loc["MSG ensemble at 5 vs global frame at 50"]
    assert row["PickCube"].startswith("+0.00 [") and row["multi-object avg"].startswith("+0.00 [")
    gap = claims.gap.loc["MSG ensemble vs object frame"]
    assert gap["5 demos"].startswith("+0.30 [") and gap["50 demos"].startswith("+0.00 [")
    assert "MSG ensemble vs object frame (StackCube)" in claims.gap.index
    first, second = claims.lines
    assert "MSG ensemble with 5 demos minus global frame with 50" in first and "not separated" in first
    assert "+0.30 [" in second and "the gap changed by -0.30 [" in second and "it shrank" in second
    md = write_report(suite, suite_dir, tmp_path / "reports")[0].read_text()
    assert "## Data scaling: the paper's two claims" in md and "it shrank" in md


def test_scaling_claims_at_the_ceiling_give_the_gap_change_an_interval(tmp_path):
    # every episode of every cell succeeds, so no scene's difference varies: the change of
    # MSG's gap combines the two gaps' Newcombe intervals (80 of 80 against 80 of 80 at
    # each count) instead of collapsing to +0.00 [+0.00, +0.00]
    from msgbench.report.tables import scaling_claims

    suite, plan, suite_dir = _first_k_succeed(tmp_path, SCALING, "fig7", lambda c: 20)
    second = scaling_claims(Results(plan, suite_dir)).lines[1]
    half = np.hypot(*[newcombe_interval(80, 80, 80, 80)[1]] * 2)
    assert f"the gap changed by +0.00 [{-half:+.2f}, {half:+.2f}]" in second and half > 0.05
    assert "no change separated from 0" in second


AGAINST = """\
name: {name}
tasks: [PickCube, OpenDrawer]
demos: [10]
seeds: [0, 1]
demo_style: {style}
methods:
  - {{baseline: object_frame, name: object frame}}
  - {{composer: ensemble, weighting: exponential, name: MSG ensemble}}
eval: {{episodes: 20}}
"""


def _chosen_results(tmp_path, name: str, style: str, wins: dict[tuple[str, str], list[int]]):
    """A suite's results whose cells succeed on the chosen episode indices (same for both seeds)."""
    path = tmp_path / f"{name}.yaml"
    path.write_text(AGAINST.format(name=name, style=style))
    suite = load_suite(path)
    suite_dir = tmp_path / "results" / name
    for cell in make_plan(suite).cells:
        won = set(wins[(cell.method.label(), cell.task.name)])
        rows = [dict(episode=k, seed=s, success=k in won, success_at_end=k in won, steps=50, wall_time=1.0,
                     skill_timeouts=[]) for k, s in enumerate(cell.eval_seeds)]
        write_cell(suite_dir, cell, dict(episodes=rows), 10.0)
    return suite, suite_dir


def test_a_suite_against_another_pairs_methods_and_gaps_on_shared_scenes(tmp_path):
    """Known answers: in the waypoint suite the object frame loses 6 of 20 PickCube scenes it
    won with planner demos and MSG loses 1; OpenDrawer is the same in both. So the object
    frame changes by -0.30 on PickCube, MSG by -0.05, and MSG's gap over the object frame
    grows by +0.25; every OpenDrawer entry is 0."""
    from msgbench.report.tables import against_table, gap_change, gap_change_table

    of, msg = "object frame", "MSG ensemble"
    planner = {(of, "PickCube"): range(12), (msg, "PickCube"): range(14),
               (of, "OpenDrawer"): range(20), (msg, "OpenDrawer"): range(20)}
    waypoints = {**planner, (of, "PickCube"): range(6), (msg, "PickCube"): range(1, 14)}
    a = _chosen_results(tmp_path, "wp", "waypoints", waypoints)
    b = _chosen_results(tmp_path, "pl", "planner", planner)
    ra, rb = (Results(make_plan(s), d) for s, d in (a, b))
    deltas = against_table(ra, rb, 10)
    assert deltas.loc[of, "PickCube"].startswith("-0.30 [") and deltas.loc[msg, "PickCube"].startswith("-0.05 [")
    assert deltas.loc[of, "OpenDrawer"].startswith("+0.00 [")
    # the paired interval of the object frame's change: 6 of 20 scenes lost in each of two seeds
    d = gap_change(ra, rb, msg, of, ["PickCube"], 10)
    assert d[0] == pytest.approx(0.25) and 0.0 < d[1] < 0.25 < d[2] < 0.5
    gaps = gap_change_table(ra, rb, 10)
    assert list(gaps.index) == [f"{msg} vs {of}"] and gaps.loc[f"{msg} vs {of}", "PickCube"].startswith("+0.25 [")
    # OpenDrawer: every episode succeeds in all four cells, so no scene varies; the interval
    # combines the two suites' gap intervals (Newcombe's for 40 of 40 against 40 of 40)
    # instead of collapsing to a point
    newcombe = newcombe_interval(40, 40, 40, 40)[1]
    d = gap_change(ra, rb, msg, of, ["OpenDrawer"], 10)
    assert d[0] == 0.0 and d[2] == pytest.approx(-d[1]) == pytest.approx(np.hypot(newcombe, newcombe))
    assert gaps.loc[f"{msg} vs {of}", "OpenDrawer"] == f"+0.00 [{d[1]:+.2f}, {d[2]:+.2f}]"
    md = write_report(a[0], a[1], tmp_path / "reports", against=(b[0], b[1]))[0].read_text()
    assert "## Against pl (10 demos)" in md and "waypoints style; OpenDrawer: the planner's demos" in md
    # cells that do not share their scenes are not paired: a suite of other evaluation seeds
    other = load_suite(tmp_path / "pl.yaml").model_copy(update={"name": "pl"})
    other = other.model_copy(update={"eval": other.eval.model_copy(update={"split": "val"})})
    moved = tmp_path / "moved"
    for cell in make_plan(other).cells:
        won = set(planner[(cell.method.label(), cell.task.name)])
        rows = [dict(episode=k, seed=s, success=k in won, success_at_end=k in won, steps=50, wall_time=1.0,
                     skill_timeouts=[]) for k, s in enumerate(cell.eval_seeds)]
        write_cell(moved, cell, dict(episodes=rows), 10.0)
    rv = Results(make_plan(other), moved)
    assert gap_change(ra, rv, msg, of, ["PickCube"], 10) is None
    assert ra.paired_differences(of, of, ["PickCube"], 10, other=rv) is None
    assert against_table(ra, rv, 10).loc[of, "PickCube"].startswith("-0.30 [")  # unpaired, same means
    # an average needs every one of its tasks on both sides: with OpenDrawer never run there,
    # "all tasks" would compare PickCube and OpenDrawer here with PickCube alone there
    (tmp_path / "half").mkdir()
    half = _chosen_results(tmp_path / "half", "pl", "planner", planner)
    for cell in make_plan(half[0]).cells:
        if cell.task.name == "OpenDrawer":
            shutil.rmtree(half[1] / "cells" / cell.key)
    partial = against_table(ra, Results(make_plan(half[0]), half[1]), 10)
    assert partial.loc[of, "PickCube"].startswith("-0.30 [")
    assert partial.loc[of, "OpenDrawer"] == partial.loc[of, "all tasks"] == "–"


def test_report_against_takes_the_same_subset_of_the_other_suite(tmp_path):
    """`report A --tasks/--seeds ... --against B` compares those cells of B, not the part of B
    that B's last run chose: here B's last run was OpenDrawer at seed 1 alone, and PickCube's
    change (-0.30, as in the test above) must still be in the table."""
    import json

    from typer.testing import CliRunner

    from msgbench.cli import app

    of, msg = "object frame", "MSG ensemble"
    planner = {(of, "PickCube"): range(12), (msg, "PickCube"): range(14),
               (of, "OpenDrawer"): range(20), (msg, "OpenDrawer"): range(20)}
    a = _chosen_results(tmp_path, "wp", "waypoints", {**planner, (of, "PickCube"): range(6)})
    b = _chosen_results(tmp_path, "pl", "planner", planner)
    for s, d in (a, b):  # what each suite's last run wrote
        last = s.model_copy(update={"seeds": [1], "tasks": [t for t in s.tasks if t.name == "OpenDrawer"]})
        (d / "suite.json").write_text(json.dumps(last.model_dump(mode="json")))
    out = tmp_path / "reports"
    res = CliRunner().invoke(app, ["report", str(tmp_path / "wp.yaml"), "--tasks", "PickCube,OpenDrawer",
                                   "--seeds", "0,1", "--against", "pl", "--results", str(tmp_path / "results"),
                                   "--out", str(out)])
    assert res.exit_code == 0, res.output
    md = (out / "wp.md").read_text()
    section = md.split("## Against pl (10 demos)")[1].split("\n## ")[0]
    assert "`pl`'s cells: unknown commit (8 cells" in section
    header, _, *rows = [line for line in section.splitlines() if line.startswith("|")]
    assert header.split(" | ")[1:3] == ["PickCube", "OpenDrawer"]
    row = next(r for r in rows if r.startswith(f"| {of} |")).split(" | ")
    assert row[1].startswith("-0.30 [") and row[2].startswith("+0.00 [")


TAB2 = """\
name: tab2
tasks: [PickCube]
demos: [10]
seeds: [0, 1]
methods:
  - grid:
      composer: [mcmc, ensemble, flow]
      weighting: [exponential, logvar_6d, logvar_2d]
eval: {episodes: 20}
"""
# successes out of 20 per (composer, weighting); the first k scenes succeed, so a pair's
# differences are 1 on the scenes between the two counts and 0 elsewhere
TAB2_WINS = {("ensemble", "exponential"): 8, ("flow", "exponential"): 12, ("mcmc", "exponential"): 18,
             ("ensemble", "logvar_6d"): 10, ("flow", "logvar_6d"): 10, ("mcmc", "logvar_6d"): 14,
             ("ensemble", "logvar_2d"): 20, ("flow", "logvar_2d"): 20, ("mcmc", "logvar_2d"): 20}


def test_composer_and_2d_deltas_are_paired_known_answers(tmp_path):
    from msgbench.report.tables import composer_delta_table, weighting_2d_table

    suite, plan, suite_dir = _first_k_succeed(tmp_path, TAB2, "tab2",
                                              lambda c: TAB2_WINS[(c.method.composer, c.method.weighting)])
    r = Results(plan, suite_dir)
    comp = composer_delta_table(r, 10)
    # composers in ensemble, flow, flow + MCMC order, whatever the suite's order
    assert list(comp.columns) == ["flow vs ensemble", "flow + MCMC vs flow"]
    assert list(comp.index) == ["exponential", "logvar_6d", "logvar_2d"]
    assert comp.loc["exponential", "flow vs ensemble"].startswith("+0.20 [")
    assert comp.loc["exponential", "flow + MCMC vs flow"].startswith("+0.30 [")
    lo, hi = (float(x) for x in comp.loc["exponential", "flow + MCMC vs flow"].split("[")[1].rstrip("]").split(","))
    assert 0 < lo < 0.30 < hi < 0.6  # 6 of 20 scenes apart in both seeds: clear of 0
    # equal counts on the same scenes: no difference on any scene, Newcombe's interval around 0
    lo, hi = (float(x) for x in comp.loc["logvar_6d", "flow vs ensemble"].split("[")[1].rstrip("]").split(","))
    assert comp.loc["logvar_6d", "flow vs ensemble"].startswith("+0.00 [") and lo < 0 < hi
    two = weighting_2d_table(r, 10)
    assert list(two.index) == ["logvar_2d vs logvar_6d"]
    assert list(two.columns) == ["ensemble", "flow", "flow + MCMC"]
    assert two.loc["logvar_2d vs logvar_6d", "ensemble"].startswith("+0.50 [")
    assert two.loc["logvar_2d vs logvar_6d", "flow + MCMC"].startswith("+0.30 [")
    md_path, _ = write_report(suite, suite_dir, tmp_path / "reports")
    assert "## Composer x weighting: paired differences (10 demos)" in md_path.read_text()
