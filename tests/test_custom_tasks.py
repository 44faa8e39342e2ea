"""msgbench's own articulated envs (OpenDrawer-v1, TurnTap-v1) and task specs; their
experts, as every task's, are checked in tests/test_tasks.py."""


import pytest
import torch

from msgbench.tasks.env import make_env, read_frames, read_objects
from msgbench.tasks.motion import Motion
from msgbench.tasks.registry import get_task

ARTICULATED = ("OpenDrawer", "TurnTap")
# name -> (articulation attribute, push: joint force N or torque N m, held for PUSH_STEPS steps)
ART = {"OpenDrawer": ("cabinet", 5.0), "TurnTap": ("tap", 0.5)}
PUSH_STEPS = 2  # control steps (0.1 s) of applied joint force
HOLD_TOL = 1e-4  # m or rad: drift allowed over 100 steps with nothing touching the joint
# A push moves the joint a little, not all the way (frictionless, the tap swings to its
# 90 deg limit and the drawer runs 4 cm), and it stops when the push ends.
PUSH_RANGE = {"OpenDrawer": (1e-4, 5e-3), "TurnTap": (1e-3, 0.05)}


@pytest.fixture(scope="module", params=ARTICULATED)
def art_env(request):
    spec = get_task(request.param)
    env = make_env(spec)
    yield spec, env
    env.close()


def qpos(env) -> float:
    return float(env.unwrapped.joint_qpos[0])


@pytest.mark.slow
@pytest.mark.sim
def test_makes_resets_steps_and_reads_its_frames(art_env):
    spec, env = art_env
    obs, info = env.reset(seed=0)
    assert obs.shape[0] == 1 and torch.isfinite(obs).all()
    ok = env.unwrapped.evaluate()["success"]
    assert ok.dtype == torch.bool and ok.shape == (1,)
    obs, _, _, _, info = env.step(torch.as_tensor(env.action_space.sample()))
    assert torch.isfinite(obs).all() and info["success"].shape == (1,)
    frames, objects = read_frames(spec, env), read_objects(spec, env)
    assert frames["handle"].shape == (1, 7) and set(objects) == set(spec.objects)
    # the handle link's frame is its grasp point, above the table
    assert 0.05 < float(frames["handle"][0, 2]) < 0.3


@pytest.mark.slow
@pytest.mark.sim
def test_joint_holds_without_contact_and_a_push_moves_it_a_bounded_amount(art_env):
    spec, env = art_env
    env.reset(seed=0)
    art_name, force = ART[spec.name]
    art = getattr(env.unwrapped, art_name)
    m = Motion(env)  # holding the rest pose: nothing touches the articulation
    q0 = qpos(env)
    m.hold(100)
    drift = abs(qpos(env) - q0)
    assert drift < HOLD_TOL, f"{spec.name}: joint drifted {drift:.2e} in 100 steps"
    q1 = qpos(env)
    art.set_qf(torch.tensor([[force]]))  # the joint force persists until cleared
    m.hold(PUSH_STEPS)
    art.set_qf(torch.tensor([[0.0]]))
    m.hold(20)
    pushed = qpos(env) - q1
    lo, hi = PUSH_RANGE[spec.name]
    assert lo < pushed < hi, f"{spec.name}: push moved the joint {pushed:.4f}"
    q2 = qpos(env)
    m.hold(20)
    assert abs(qpos(env) - q2) < 0.1 * pushed  # damping and friction stop it


@pytest.mark.slow
@pytest.mark.sim
def test_randomisation_varies_the_pose_within_the_configured_area(art_env):
    spec, env = art_env
    u = env.unwrapped
    art_name = ART[spec.name][0]
    poses = []
    for seed in range(5):
        env.reset(seed=seed)
        poses.append(getattr(u, art_name).pose.raw_pose[0].to(torch.float64))
    poses = torch.stack(poses)
    xy, yaw = poses[:, :2], 2 * torch.atan2(poses[:, 6], poses[:, 3])
    assert float(xy.std(0).max()) > 0.01 and float(yaw.std()) > 0.03  # it does vary
    centre = torch.tensor(u.spawn_center, dtype=torch.float64)
    assert float((xy - centre).abs().max()) <= u.spawn_half_size + 1e-6
    assert float(yaw.abs().max()) <= u.yaw_range + 1e-6
    assert torch.allclose(poses[:, 2], torch.zeros(5, dtype=torch.float64), atol=1e-6)  # on the table


@pytest.mark.slow
@pytest.mark.sim
def test_randomisation_area_is_an_env_kwarg():
    spec = get_task("OpenDrawer")
    env = make_env(spec, spawn_center=(0.25, 0.02), spawn_half_size=0.0, yaw_range=0.0)
    try:
        env.reset(seed=3)
        pose = env.unwrapped.cabinet.pose.raw_pose[0].to(torch.float64)
    finally:
        env.close()
    expected = torch.tensor([0.25, 0.02, 0.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    assert torch.allclose(pose, expected, atol=1e-6)


def test_specs_name_the_handle_and_the_pyramid_skills():
    for name in ARTICULATED:
        spec = get_task(name)
        assert [s.stream_frames for s in spec.skills] == [("EE", "handle"), ("EE", "handle")]
        assert "handle_link" in spec.objects
    pyramid = get_task("StackPyramid")
    assert [s.name for s in pyramid.skills] == ["graspA", "placeA", "graspC", "placeC"]
    assert pyramid.skills[-1].stream_frames == ("cubeC", "cubeA", "cubeB")  # three streams
    assert len(pyramid.skills[-1].stream_frames) == 3
