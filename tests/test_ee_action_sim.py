"""pose_to_ee_action drives the real Panda in ManiSkill to the requested world pose."""

import pytest
import torch

import msgbench.geometry as g

pytestmark = [pytest.mark.slow, pytest.mark.sim]


def test_pd_ee_pose_action_reaches_world_target():
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the envs)

    env = gym.make("PickCube-v1", obs_mode="state", control_mode="pd_ee_pose", robot_uids="panda",
                   sim_backend="physx_cpu", render_backend="none")
    try:
        env.reset(seed=0)
        agent = env.unwrapped.agent
        tcp = agent.tcp.pose.raw_pose.to(torch.float64)  # (1, 7) wxyz, world
        root = agent.robot.pose.raw_pose.to(torch.float64)
        turn = g.make_pose(torch.tensor([[0.05, -0.04, 0.06]], dtype=torch.float64),
                           g.quat_exp(torch.tensor([[0.0, 0.0, 0.35]], dtype=torch.float64)))
        # translate in world, rotate about the world z axis through the TCP
        target = g.make_pose(tcp[:, :3] + turn[:, :3], g.quat_mul(turn[:, 3:], tcp[:, 3:]))
        action = g.pose_to_ee_action(target, root, gripper=torch.ones(1, dtype=torch.float64))
        for _ in range(40):
            env.step(action.to(torch.float32))
        reached = agent.tcp.pose.raw_pose.to(torch.float64)
        assert float((reached[:, :3] - target[:, :3]).norm()) < 5e-3  # metres
        assert float(g.quat_angle(reached[:, 3:], target[:, 3:])) < 0.03  # radians
        # and the start pose was far from the target, so the check can fail
        assert float((tcp[:, :3] - target[:, :3]).norm()) > 0.05
    finally:
        env.close()
