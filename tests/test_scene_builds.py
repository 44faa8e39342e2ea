"""tasks.batch.scene_builds: ManiSkill's per-scene gc.collect sees only new objects inside it,
and every object is visible to the collector again afterwards."""

import gc

import pytest

from msgbench.tasks.batch import scene_builds
from msgbench.tasks.env import make_envs
from msgbench.tasks.registry import get_task


def test_nothing_stays_frozen_after_a_build_even_when_it_fails():
    with scene_builds():
        assert gc.get_freeze_count() > 0  # what was alive before is out of the collections' scan
    assert gc.get_freeze_count() == 0
    with pytest.raises(RuntimeError), scene_builds():
        raise RuntimeError("a build that fails")
    assert gc.get_freeze_count() == 0


def test_closing_envs_clears_every_scene_and_unfreezes():
    envs = make_envs(get_task("PickCube"), 2)
    envs.reset([0, 1])
    assert all(env.unwrapped.scene is not None for env in envs.envs)
    envs.close()
    assert all(env.unwrapped.scene is None for env in envs.envs)
    assert gc.get_freeze_count() == 0
