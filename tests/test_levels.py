"""Variation levels: the table, a suite's task levels and their keys, and the calibration rule."""

import json
import textwrap

import pandas as pd
import pytest
from typer.testing import CliRunner

from msgbench.cli import app
from msgbench.suite import SuiteError, load_suite
from msgbench.suite.plan import make_plan, task_spec
from msgbench.suite.schema import Method, TaskEntry
from msgbench.tasks.levels import DEFAULT, LEVEL_ORDER, LEVELS, UnknownLevelError, level_options, task_levels
from msgbench.tasks.registry import all_tasks
from msgbench.tasks.variation import Variation
from tests.benchmark_scripts import ROOT, load_benchmark

SUITE = """\
name: t
tasks: {tasks}
demos: [5]
methods: [object_frame]
eval: {{episodes: 3, split: val}}
"""


def write(tmp_path, tasks: str, name: str = "s.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(SUITE.format(tasks=tasks)))
    return p


def test_every_level_is_a_variation_the_task_offers():
    assert set(LEVELS) <= set(all_tasks())
    for name, spec in all_tasks().items():
        levels = task_levels(name)
        assert next(iter(levels)) == DEFAULT and levels[DEFAULT] == {}
        assert list(levels) == [lv for lv in LEVEL_ORDER if lv in levels]  # easiest first
        for level, options in levels.items():
            var = Variation.from_options(options)  # valid options
            assert var.spawn_scale == 1.0 or spec.spawn_groups, (name, level)
            assert var.yaw_scale == 1.0 or spec.yaw_groups, (name, level)
            assert var.object_scale == 1.0 or spec.size_attrs, (name, level)
            assert not var.changes_scene, (name, level)  # a level is harder, not another look
            if level != DEFAULT:
                assert options, (name, level)


def test_the_calibrated_tasks_have_a_level_beyond_the_default():
    for name in ("OpenDrawer", "TurnTap", "PickCube", "StackCube", "PegInsertionSide", "PlugCharger"):
        assert len(task_levels(name)) > 1, name


def test_an_unknown_level_names_the_task_and_its_levels():
    with pytest.raises(UnknownLevelError, match=r"task PickCube has no level 'hard'; its levels: default, wide"):
        level_options("PickCube", "hard")


def _keys(plan):
    return (sorted(plan.demo_jobs), sorted(plan.stream_jobs), [c.key for c in plan.cells])


def test_the_default_level_keeps_every_key(tmp_path):
    plain = make_plan(load_suite(write(tmp_path, "[PickCube, {name: StackCube, env_kwargs: {sim_freq: 100}}]")))
    given = make_plan(load_suite(write(tmp_path, "[{name: PickCube, level: default}, "
                                                 "{name: StackCube, env_kwargs: {sim_freq: 100}, level: default}]",
                                       "d.yaml")))
    assert _keys(plain) == _keys(given)
    assert "level" not in plain.cells[0].identity()["task"]
    assert task_spec(given.suite.tasks[0]).variation == {}


def test_a_level_changes_the_demos_and_every_cell(tmp_path):
    base = make_plan(load_suite(write(tmp_path, "[PickCube]")))
    wide = make_plan(load_suite(write(tmp_path, "[PickCube@wide]", "w.yaml")))
    assert wide.suite.tasks[0] == TaskEntry(name="PickCube", level="wide")
    assert task_spec(wide.suite.tasks[0]).variation == level_options("PickCube", "wide")
    assert not set(wide.demo_jobs) & set(base.demo_jobs)
    assert not set(wide.stream_jobs) & set(base.stream_jobs)
    assert not {c.key for c in wide.cells} & {c.key for c in base.cells}
    assert wide.cells[0].describe()["level"] == "wide" and wide.cells[0].variation_options == {}


def test_a_task_may_be_listed_once_per_level(tmp_path):
    both = load_suite(write(tmp_path, "[PickCube, {name: PickCube, level: wide}]"))
    assert [t.label for t in both.tasks] == ["PickCube", "PickCube@wide"]
    assert len(make_plan(both).demo_jobs) == 2
    with pytest.raises(SuiteError, match="tasks are listed twice"):
        load_suite(write(tmp_path, "[PickCube@wide, {name: PickCube, level: wide}]", "twice.yaml"))


def test_the_command_line_tasks_keep_the_suites_levels(tmp_path):
    path = write(tmp_path, "[PickCube, PickCube@wide, {name: StackCube, level: wide}]")
    assert [t.label for t in load_suite(path, {"tasks": ["PickCube"]}).tasks] == ["PickCube", "PickCube@wide"]
    assert [t.label for t in load_suite(path, {"tasks": ["PickCube@wide"]}).tasks] == ["PickCube@wide"]
    assert [t.label for t in load_suite(path, {"tasks": ["StackCube", "PushCube"]}).tasks] == ["StackCube@wide",
                                                                                            "PushCube"]


def test_validate_refuses_an_unknown_level(tmp_path):
    path = write(tmp_path, "\n  - PickCube\n  - {name: OpenDrawer, level: hardest}")
    result = CliRunner().invoke(app, ["validate", str(path), "--results", str(tmp_path / "r")])
    assert result.exit_code == 2 and "Traceback" not in result.output
    levels = ", ".join(task_levels("OpenDrawer"))
    assert "s.yaml:4: tasks[1].level" in result.output
    assert f"task OpenDrawer has no level 'hardest'; its levels: {levels}" in result.output


def test_validate_accepts_the_calibration_suite(tmp_path):
    result = CliRunner().invoke(app, ["validate", str(ROOT / "suites" / "calibrate_levels.yaml"), "--json",
                                      "--results", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    suite = load_suite(ROOT / "suites" / "calibrate_levels.yaml")
    assert suite.eval.split == "val" and suite.demos == [10]
    assert [m.baseline for m in suite.methods] == ["object_frame"]
    expected = [(name, level) for name in ("OpenDrawer", "TurnTap", "PickCube", "StackCube", "PegInsertionSide",
                                           "PlugCharger") for level in task_levels(name)]
    assert [(t.name, t.level) for t in suite.tasks] == expected
    assert json.loads(result.stdout)["cells"] == len(expected) * len(suite.seeds)


# ------------------------------------------------------------------ the selection rule
def _calibrate():
    return load_benchmark("calibrate_levels")


OBJECT_FRAME = Method(baseline="object_frame", name="object frame")


def _table(rates: dict[tuple[str, str], list[int]], method: str = "object frame", episodes: int = 30):
    """One done cell per (task, level) and training seed, with these successes."""
    return pd.DataFrame([dict(task=task, level=level, method=method, status="done", successes=w, episodes=episodes)
                         for (task, level), wins in rates.items() for w in wins])


def test_the_rule_picks_the_first_level_in_the_band():
    table = _table({("A", "default"): [30, 29], ("A", "wide"): [15, 18], ("A", "wider"): [12, 10],
                    ("B", "default"): [20, 22], ("B", "wide"): [5, 6]})
    tasks = [("A", "default"), ("A", "wide"), ("A", "wider"), ("B", "default"), ("B", "wide")]
    out = _calibrate().select_levels(table, {"object frame": OBJECT_FRAME}, "object frame", tasks)
    assert out["A"]["chosen"] == "wide" and out["B"]["chosen"] == "default"
    wide = out["A"]["levels"]["wide"]
    assert wide["successes"] == 33 and wide["episodes"] == 60 and wide["success"] == pytest.approx(0.55)
    assert wide["ci95"][0] < 0.55 < wide["ci95"][1]


def test_the_band_is_inclusive():
    assert _calibrate().choose({"default": dict(success=0.7, ci95=[0.6, 0.8], cells=1, cells_done=1)})[0] == "default"
    assert _calibrate().choose({"default": dict(success=0.3, ci95=[0.2, 0.4], cells=1, cells_done=1)})[0] == "default"


def test_no_level_in_the_band_is_none_with_the_measured_reason():
    cal = _calibrate()
    table = _table({("A", "default"): [30], ("A", "wide"): [28], ("B", "default"): [27], ("B", "wide"): [3],
                    ("C", "default"): [2]})
    tasks = [("A", "default"), ("A", "wide"), ("B", "default"), ("B", "wide"), ("C", "default")]
    out = cal.select_levels(table, {"object frame": OBJECT_FRAME}, "object frame", tasks)
    assert out["A"]["chosen"] == "none" and "every level is above 0.70" in out["A"]["reason"]
    assert "default 1.00" in out["A"]["reason"] and "wide 0.93" in out["A"]["reason"]
    assert out["B"]["chosen"] == "none" and "between two levels" in out["B"]["reason"]
    assert out["C"]["chosen"] == "none" and "every level is below 0.30" in out["C"]["reason"]


def test_an_unfinished_level_stops_the_rule():
    table = _table({("A", "default"): [30]})
    table = pd.concat([table, pd.DataFrame([dict(task="A", level="wide", method="object frame", status="missing",
                                                 successes=None, episodes=None)])])
    out = _calibrate().select_levels(table, {"object frame": OBJECT_FRAME}, "object frame",
                                     [("A", "default"), ("A", "wide")])
    assert out["A"]["chosen"] == "none" and "level wide is not complete (0 of 1 cells done)" in out["A"]["reason"]


@pytest.mark.parametrize("method", [Method(composer="flow", weighting="exponential"), Method(baseline="acpl"),
                                    Method(baseline="object_frame", frame_source="sift"), None])
def test_the_rule_refuses_any_method_but_the_object_frame_baseline(method):
    cal = _calibrate()
    methods = {"object frame": OBJECT_FRAME} if method is None else {"other": method}
    table = _table({("A", "default"): [15]}, method="other")
    with pytest.raises(cal.NotTheBaseline, match="reads the object-frame baseline only"):
        cal.select_levels(table, methods, "other", [("A", "default")])


def test_the_report_keeps_a_tasks_levels_apart(tmp_path):
    from msgbench.report.tables import Results, main_table
    from msgbench.results import collect_table
    from msgbench.run.results import write_cell

    plan = make_plan(load_suite(write(tmp_path, "[PickCube, PickCube@wide]")))
    suite_dir = tmp_path / "results" / "t"
    for cell in plan.cells:
        wins = 3 if cell.task.level == DEFAULT else 1
        rows = [dict(episode=k, seed=s, success=k < wins, success_at_end=k < wins, steps=50, wall_time=1.0,
                     skill_timeouts=[]) for k, s in enumerate(cell.eval_seeds)]
        write_cell(suite_dir, cell, dict(episodes=rows), 1.0)
    table = collect_table(suite_dir, plan)
    assert sorted(zip(table["task"], table["level"])) == [("PickCube", "default"), ("PickCube", "wide")]
    r = Results(plan, suite_dir)
    assert r.tasks == ["PickCube", "PickCube@wide"]
    assert r.stat("object_frame", ["PickCube"], 5).mean == 1.0
    assert r.stat("object_frame", ["PickCube@wide"], 5).mean == pytest.approx(1 / 3)
    assert {"PickCube", "PickCube@wide", "multi-object avg"} <= set(main_table(r, 5).columns)


def test_a_worker_keeps_the_envs_of_each_level_apart(monkeypatch):
    from msgbench.run import stages

    class Envs:
        def close(self):
            pass

    monkeypatch.setattr(stages, "make_envs", lambda *a, **k: Envs())
    pool = stages.EnvPool()
    default, wide = (task_spec(TaskEntry(name="PickCube", level=lv)) for lv in ("default", "wide"))
    first = pool.get(default, 2, False, None, {})
    assert pool.get(wide, 2, False, None, {}) is not first
    assert pool.get(default, 2, False, None, {}) is first


def _run_calibrate(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    """benchmarks/calibrate_levels.py's main() with these arguments: (exit status, stderr, stdout)."""
    import sys

    script = _calibrate()
    monkeypatch.setattr(sys, "argv", ["calibrate_levels.py", *args])
    try:
        script.main()
        code = 0
    except SystemExit as e:
        code = 0 if e.code in (None, 0) else 1
        if isinstance(e.code, str):
            print(e.code, file=sys.stderr)
    captured = capsys.readouterr()
    return code, captured.err, captured.out


def test_the_calibration_script_writes_the_chosen_levels(tmp_path, monkeypatch, capsys):
    from msgbench.run.results import write_cell

    suite_file = ROOT / "suites" / "calibrate_levels.yaml"
    plan = make_plan(load_suite(suite_file))
    rates = {"default": 1.0, "wide": 0.5, "wider": 0.2}  # every task: wide is the first in the band
    for cell in plan.cells:
        wins = round(rates[cell.task.level] * len(cell.eval_seeds))
        rows = [dict(episode=k, seed=s, success=k < wins, success_at_end=k < wins, steps=50, wall_time=1.0,
                     skill_timeouts=[]) for k, s in enumerate(cell.eval_seeds)]
        write_cell(tmp_path / "results" / plan.suite.name, cell, dict(episodes=rows), 1.0)
    out = tmp_path / "variation.json"
    code, err, _ = _run_calibrate(monkeypatch, capsys, str(suite_file), "--results", str(tmp_path / "results"),
                                  "--out", str(out))
    assert code == 0, err
    got = json.loads(out.read_text())
    assert got["method"] == "object frame" and got["split"] == "val" and got["band"] == [0.3, 0.7]
    assert got["seeds"] == [5000, 5029] and "commit" in got
    assert {t: r["chosen"] for t, r in got["tasks"].items()} == {t: "wide" for t in got["tasks"]}
    wide = got["tasks"]["PickCube"]["levels"]["wide"]
    assert wide["options"] == level_options("PickCube", "wide") and wide["episodes"] == 30 * len(plan.suite.seeds)
    assert wide["ci95"][0] < 0.5 < wide["ci95"][1]
    code, err, _ = _run_calibrate(monkeypatch, capsys, str(suite_file), "--results", str(tmp_path / "results"),
                                  "--out", str(out), "--method", "global")
    assert code != 0 and "reads the object-frame baseline only" in err


def test_the_calibration_script_refuses_the_evaluation_seeds(monkeypatch, capsys):
    code, err, _ = _run_calibrate(monkeypatch, capsys, str(ROOT / "suites" / "smoke.yaml"))
    assert code != 0 and "smoke.yaml: eval.split is 'test'" in err


def test_the_calibration_script_names_the_levels_still_needed(tmp_path, monkeypatch, capsys):
    """--next: a task's first unmeasured level once every level before it is above the
    band; nothing for a task decided (in the band) or beyond help (below it)."""
    from msgbench.run.results import write_cell

    suite_file = ROOT / "suites" / "calibrate_levels.yaml"
    plan = make_plan(load_suite(suite_file))
    measured = {("PickCube", "default"): 1.0, ("PickCube", "wide"): 0.9, ("StackCube", "default"): 0.5,
                ("PegInsertionSide", "default"): 0.1, ("TurnTap", "default"): 1.0, ("OpenDrawer", "default"): 1.0}
    for cell in plan.cells:
        rate = measured.get((cell.task.name, cell.task.level))
        if rate is None:
            continue
        wins = round(rate * len(cell.eval_seeds))
        rows = [dict(episode=k, seed=s, success=k < wins, success_at_end=k < wins, steps=50, wall_time=1.0,
                     skill_timeouts=[]) for k, s in enumerate(cell.eval_seeds)]
        write_cell(tmp_path / "results" / plan.suite.name, cell, dict(episodes=rows), 1.0)
    code, err, out = _run_calibrate(monkeypatch, capsys, str(suite_file), "--results", str(tmp_path / "results"),
                                    "--next")
    assert code == 0, err
    assert out.strip() == (f"msgbench run {suite_file} --tasks OpenDrawer@wide,TurnTap@wide,PickCube@wider,"
                           "PlugCharger")
