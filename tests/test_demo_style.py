"""Demo styles: the planner's (today's experts) and the waypoint style, which lifts the
grasped object on a pose attached to it before any target-relative move, as RLBench's
task waypoints do. The planner style keeps every key; the waypoint style is its own demo
set, and its demos succeed in ManiSkill."""

import dataclasses

import numpy as np
import pytest

from msgbench.data.demos import demo_key
from msgbench.suite import SuiteError, load_suite
from msgbench.suite.plan import make_plan
from msgbench.tasks.motion import WAYPOINT_LIFT, Motion

SUITE = """name: styles
tasks: [PickCube]
demos: [3]
methods: [object_frame]
train: {early_stop: true}
"""


def _plan(tmp_path, extra: str = ""):
    path = tmp_path / "s.yaml"
    path.write_text(SUITE + extra)
    return make_plan(load_suite(path))


def test_the_planner_style_keeps_every_key_and_the_waypoint_style_changes_them(tmp_path):
    args = ("PickCube", "PickCube-v1", 1, 0, 3, {}, {})
    assert demo_key(*args) == demo_key(*args, "planner") != demo_key(*args, "waypoints")
    plain, planner, waypoints = _plan(tmp_path), _plan(tmp_path, "demo_style: planner\n"), \
        _plan(tmp_path, "demo_style: waypoints\n")
    assert sorted(plain.demo_jobs) == sorted(planner.demo_jobs) and [c.key for c in plain.cells] == \
        [c.key for c in planner.cells]
    assert {j.style for j in waypoints.demo_jobs.values()} == {"waypoints"}  # the held-out demos too
    assert set(waypoints.demo_jobs).isdisjoint(plain.demo_jobs)
    assert set(waypoints.stream_jobs).isdisjoint(plain.stream_jobs)
    assert {c.key for c in waypoints.cells}.isdisjoint(c.key for c in plain.cells)
    assert next(iter(waypoints.demo_jobs.values())).spec.demo_style == "waypoints"


def test_a_task_without_a_lift_keeps_the_planners_demos_in_the_waypoint_style(tmp_path):
    """OpenDrawer's expert has no grasped object to lift: its waypoint demos, streams and
    cells are the planner's (one training serves both tables); PickCube's are its own."""
    def plan(style: str):
        path = tmp_path / f"{style}.yaml"
        path.write_text("name: both\ntasks: [OpenDrawer, PickCube]\ndemos: [3]\nmethods: [object_frame]\n"
                        f"demo_style: {style}\n")
        return make_plan(load_suite(path))

    planner, waypoints = plan("planner"), plan("waypoints")
    for task, same in (("OpenDrawer", True), ("PickCube", False)):
        keys = [{k for k, j in p.demo_jobs.items() if j.task.name == task} for p in (planner, waypoints)]
        cells = [{c.key for c in p.cells if c.task.name == task} for p in (planner, waypoints)]
        assert (keys[0] == keys[1]) is same and (cells[0] == cells[1]) is same
        assert keys[0].isdisjoint(keys[1]) is not same
    od = next(j for j in waypoints.demo_jobs.values() if j.task.name == "OpenDrawer")
    assert od.style == "waypoints" and od.spec.demo_style == "planner"


def test_the_tasks_with_a_source_lift_are_the_ones_with_both_styles():
    """A task has the waypoint style exactly where its expert says where the lift goes."""
    import inspect

    from msgbench.tasks.motion import DEMO_STYLES
    from msgbench.tasks.registry import all_tasks

    for name, spec in all_tasks().items():
        lifts = "source_lift(" in inspect.getsource(inspect.getmodule(spec.expert))
        assert spec.demo_styles == (DEMO_STYLES if lifts else ("planner",)), name
    with pytest.raises(ValueError, match="OpenDrawer has no demo style 'waypoints'"):
        dataclasses.replace(all_tasks()["OpenDrawer"], demo_style="waypoints")


def test_an_unknown_style_names_the_field_and_the_styles(tmp_path):
    with pytest.raises(SuiteError, match=r"demo_style.*'planner' or 'waypoints'"):
        _plan(tmp_path, "demo_style: rrt\n")
    with pytest.raises(ValueError, match="unknown demo style 'rrt'; allowed: planner, waypoints"):
        Motion(None, style="rrt")


@pytest.mark.sim
def test_a_waypoint_demo_lifts_the_grasped_cube_before_the_goal(tmp_path):
    """PickCube in both styles from the same seed: the same grasp skill; in the waypoint
    style the carry skill first rises WAYPOINT_LIFT straight up from the grasp, and both
    demos succeed (ManiSkill's info["success"], as every kept demo)."""
    from msgbench.tasks.recording import get_demos
    from msgbench.tasks.registry import get_task

    spec = get_task("PickCube")
    planner = get_demos(spec, 1, 0, root=tmp_path).demos[0]
    lifted = get_demos(dataclasses.replace(spec, demo_style="waypoints"), 1, 0, root=tmp_path).demos[0]
    grasp_p, grasp_w = planner.skill == 0, lifted.skill == 0
    np.testing.assert_array_equal(planner.target_pose[grasp_p], lifted.target_pose[grasp_w])
    start = planner.target_pose[grasp_p][-1]
    carry = lifted.target_pose[lifted.skill == 1]
    top = int(np.argmax(carry[:, 2] >= start[2] + WAYPOINT_LIFT - 1e-9))  # the lift's end
    assert top > 0 and carry[top, 2] == pytest.approx(start[2] + WAYPOINT_LIFT)
    np.testing.assert_allclose(carry[: top + 1, :2], np.broadcast_to(start[:2], (top + 1, 2)), atol=1e-9)
    np.testing.assert_allclose(carry[: top + 1, 3:], np.broadcast_to(start[3:], (top + 1, 4)), atol=1e-9)
    straight = planner.target_pose[planner.skill == 1]
    assert np.linalg.norm(straight[0, :2] - start[:2]) > 1e-4  # the planner heads for the goal at once
