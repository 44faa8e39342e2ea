"""Variation knobs: the spawn-area scale and the object size, in real envs."""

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
