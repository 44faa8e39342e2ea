"""Variation knobs: the spawn-area scale, the yaw range and the object size, in real envs."""

import pytest
import torch

from msgbench.tasks.env import make_env, read_objects
from msgbench.tasks.motion import Motion
from msgbench.tasks.registry import all_tasks, get_task
from msgbench.tasks.variation import Variation


def _positions(spec, variation, seeds=range(5)):
    env = make_env(spec, variation=variation)
    try:
        out = []
        for s in seeds:
            env.reset(seed=s)
            out.append({k: v[0, :3] for k, v in read_objects(spec, env).items()})
        return out
    finally:
        env.close()


def test_every_task_offers_the_spawn_scale():
    assert all(spec.spawn_groups for spec in all_tasks().values())


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.parametrize("name", ["PushCube", "StackCube", "OpenDrawer"])
def test_spawn_scale_scales_offsets_and_keeps_groups_rigid(name):
    spec = get_task(name)
    base, wide = _positions(spec, None), _positions(spec, {"spawn_scale": 2.0})
    center = torch.tensor(spec.spawn_center, dtype=torch.float64)
    for group in spec.spawn_groups:
        anchor = group[0]
        for b, w in zip(base, wide):
            assert torch.allclose(w[anchor][:2] - center, 2 * (b[anchor][:2] - center), atol=1e-4)
            assert abs(float(w[anchor][2] - b[anchor][2])) < 1e-4  # height untouched
            for other in group[1:]:  # relative placement kept
                assert torch.allclose(w[other] - w[anchor], b[other] - b[anchor], atol=1e-4)


@pytest.mark.slow
@pytest.mark.sim
def test_object_scale_builds_bigger_cubes_that_the_expert_still_picks():
    spec = get_task("PickCube")
    env = make_env(spec, variation={"object_scale": 1.25})
    try:
        env.reset(seed=0)
        assert abs(float(env.unwrapped.cube_half_size) - 0.025) < 1e-9
        assert abs(float(env.unwrapped.cube.pose.p[0, 2]) - 0.025) < 1e-3  # resting on the table
        m = Motion(env, max_steps=spec.max_episode_steps)
        spec.expert(m)
        assert m.success
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.sim
def test_bad_variation_options_are_rejected():
    with pytest.raises(ValueError, match="unknown variation options"):
        Variation.from_options({"spawn": 2})
    with pytest.raises(ValueError, match="must be > 0"):
        Variation(spawn_scale=0)
    with pytest.raises(ValueError, match="no procedural object size"):
        make_env(get_task("PushCube"), variation={"object_scale": 2.0})



def _wrapped(angle: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def _pose(pose) -> torch.Tensor:
    """(1, 7) float64 of a ManiSkill Pose."""
    return torch.cat([pose.p, pose.q], -1).double()


def test_yaw_scale_turns_a_group_rigidly_about_its_anchor_and_refreshes_the_goal():
    """One PlugCharger env, reset bare and through the wrappers: the receptacle (the anchor)
    stays put and its yaw offset from pi doubles; the charger swings with it, its distance
    and its pose relative to the receptacle kept; the plugged-in goal follows the receptacle."""
    import math

    import msgbench.geometry as g
    from msgbench.tasks.variation import SpawnScale, YawScale, yaw_of

    spec = get_task("PlugCharger")
    env = make_env(spec)
    u, center = env.unwrapped, math.pi
    turned = YawScale(env, (("receptacle", "charger"),), (center,), 2.0, spec.refresh)
    spread = SpawnScale(env, spec.spawn_groups, spec.spawn_center, 2.0, spec.refresh)
    flip = g.quat_exp(torch.tensor([[0.0, 0.0, math.pi]], dtype=torch.float64))  # goal = receptacle turned by pi
    try:
        for seed in range(3):
            env.reset(seed=seed)
            a, c = _pose(u.receptacle.pose), _pose(u.charger.pose)
            turned.reset(seed=seed)
            b, d, goal = _pose(u.receptacle.pose), _pose(u.charger.pose), _pose(u.goal_pose)
            assert torch.allclose(b[:, :3], a[:, :3], atol=1e-5)  # the pivot stays
            offset = _wrapped(yaw_of(a[:, 3:]) - center)
            assert torch.allclose(_wrapped(yaw_of(b[:, 3:]) - center), 2 * offset, atol=1e-4)
            before, after = c[:, :3] - a[:, :3], d[:, :3] - b[:, :3]
            assert torch.allclose(after.norm(dim=-1), before.norm(dim=-1), atol=1e-5)  # distances kept
            assert abs(float(after[0, 2] - before[0, 2])) < 1e-5  # turned about z
            assert float((after - before).norm()) > 1e-3  # the charger did swing
            assert torch.allclose(g.to_local(d, b), g.to_local(c, a), atol=1e-4)  # rigidly
            assert torch.allclose(goal[:, :3], b[:, :3], atol=1e-5)
            assert float(g.quat_angle(goal[:, 3:], g.quat_mul(b[:, 3:], flip))) < 1e-4
            spread.reset(seed=seed)
            assert torch.allclose(_pose(u.goal_pose)[:, :3], _pose(u.receptacle.pose)[:, :3], atol=1e-5)
    finally:
        env.close()
