"""Every registered task makes, resets and steps, and its expert solves fixed seeds."""

import math

import pytest
import torch

from msgbench.tasks.env import make_env, read_frames, read_objects
from msgbench.tasks.motion import Motion
from msgbench.tasks.registry import UnknownTaskError, all_tasks, get_task

TASKS = list(all_tasks())
EXPECTED = {"PushCube", "PullCube", "PickCube", "LiftPegUpright", "StackCube",
            "PegInsertionSide", "PlugCharger", "PlaceSphere"}
EXPERT_SEEDS = (0, 17, 33)
# The articulated tasks' experts move the joint by at least 60 % of the drawer's 20 cm travel
# and by at least 60 degrees of the tap.
MIN_JOINT_TRAVEL = {"OpenDrawer": 0.12, "TurnTap": math.pi / 3}


def test_the_eight_maniskill_tasks_are_registered():
    assert EXPECTED <= set(TASKS)


def test_unknown_task_lists_the_known_ones():
    with pytest.raises(UnknownTaskError, match="known tasks: .*PickCube"):
        get_task("NoSuchTask")
    assert get_task("PickCube-v1").name == "PickCube"


@pytest.fixture(scope="module", params=TASKS)
def task_env(request):
    """Each task's env, made once for both of its tests (each resets it from its seeds)."""
    spec = get_task(request.param)
    env = make_env(spec)
    yield spec, env
    env.close()


@pytest.mark.slow
@pytest.mark.sim
def test_task_makes_resets_steps_and_seeds_are_deterministic(task_env):
    spec, env = task_env
    env.reset(seed=3)
    first = read_objects(spec, env)
    frames = read_frames(spec, env)
    assert set(frames) >= {f for s in spec.skills for f in s.stream_frames}
    env.step(torch.as_tensor(env.action_space.sample()))
    env.reset(seed=3)
    again = read_objects(spec, env)
    env.reset(seed=4)
    other = read_objects(spec, env)
    for obj in spec.objects:
        assert torch.allclose(first[obj], again[obj], atol=1e-6), obj
    moved = max(float((first[o] - other[o]).abs().max()) for o in spec.objects)
    assert moved > 1e-3  # a different seed places something elsewhere


@pytest.mark.slow
@pytest.mark.sim
def test_expert_solves_fixed_seeds_and_labels_every_skill(task_env):
    spec, env = task_env
    for seed in EXPERT_SEEDS:
        env.reset(seed=seed)
        u = env.unwrapped
        assert not bool(u.evaluate()["success"].any()), "success already at reset"
        q0 = float(u.joint_qpos[0]) if spec.name in MIN_JOINT_TRAVEL else None
        m = Motion(env, max_steps=spec.max_episode_steps)
        spec.expert(m)
        assert m.success, f"{spec.name} expert failed seed {seed}"
        assert bool(u.evaluate()["success"].all())
        assert sorted(set(m.skill_ids)) == list(range(spec.n_skills))
        assert m.skill_ids == sorted(m.skill_ids)  # skills in order
        if q0 is not None:
            assert float(u.joint_qpos[0]) - q0 >= MIN_JOINT_TRAVEL[spec.name], seed
