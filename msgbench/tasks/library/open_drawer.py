"""OpenDrawer-v1 (msgbench's own env): grasp the drawer's handle bar, pull the drawer open."""

from __future__ import annotations

import numpy as np
import torch

import msgbench.geometry as g
from msgbench.frames import EE_FRAME
from msgbench.tasks.env import actor
from msgbench.tasks.experts import sapien_to_tensor
from msgbench.tasks.motion import DTYPE, GRIPPER_CLOSED, Motion, world_pose
from msgbench.tasks.spec import Skill, TaskSpec

PULL_FRACTION = 0.8  # of the joint's travel; success needs the env's open_fraction (0.6)
DOWN = torch.tensor([0.0, 0.0, -1.0], dtype=DTYPE)


def axes(pose: torch.Tensor) -> torch.Tensor:
    """(3, 3) rotation matrix of a (1, 7) pose; column i is its local axis i in world."""
    return g.quat_to_matrix(pose[:, 3:])[0]


def facing_grasp(m: Motion, approaching: torch.Tensor, closing: torch.Tensor, center: torch.Tensor) -> torch.Tensor:
    """TCP grasp pose (1, 7) at center; of the two closing signs, the one nearer the current
    commanded rotation, so the wrist never turns by half a turn for a symmetric grasp."""
    a, c, p = (v.reshape(3).numpy().astype(np.float64) for v in (approaching, closing, center))
    poses = [sapien_to_tensor(m.agent.build_grasp_pose(a, s * c, p)) for s in (1.0, -1.0)]
    return min(poses, key=lambda pose: float(g.quat_angle(pose[:, 3:], m.target[:, 3:])))


def offset_along(pose: torch.Tensor, direction: torch.Tensor, dist: float) -> torch.Tensor:
    """pose translated by dist along a world direction (3,)."""
    out = pose.clone()
    out[:, :3] += dist * direction.reshape(1, 3).to(DTYPE)
    return out


def expert(m: Motion) -> None:
    u = m.unwrapped
    handle = m.pose("handle_link")
    # top-down, fingers closing along the cabinet's x (across the horizontal bar), so the pull
    # presses the front finger's pad on the bar instead of relying on friction
    grasp = facing_grasp(m, DOWN, axes(handle)[:, 0], handle[0, :3])
    m.move_to(offset_along(grasp, DOWN, -0.08), lin_speed=0.015, settle=3)
    m.move_to(grasp, lin_speed=0.006, settle=2)
    m.set_gripper(GRIPPER_CLOSED, steps=8)
    m.next_skill()
    # pull along the prismatic joint's axis (its frame's x), to PULL_FRACTION of its travel
    joint = u.handle_link.joint
    axis = axes(world_pose(joint.get_global_pose()))[:, 0]
    travel = float(joint.limits.reshape(-1)[1])  # limits are [0, travel]
    left = PULL_FRACTION * travel - float(u.joint_qpos[0])
    m.move_to(offset_along(m.target, axis, left), lin_speed=0.006, settle=6)


SPEC = TaskSpec(
    name="OpenDrawer",
    env_id="OpenDrawer-v1",
    max_episode_steps=130,
    objects=("handle_link", "cabinet"),
    frame_readers={"handle": actor("handle_link")},
    skills=(Skill("grasp", (EE_FRAME, "handle")), Skill("open", (EE_FRAME, "handle"))),
    expert=expert,
    spawn_groups=(("cabinet",),),
    spawn_center=(0.3, 0.0),
    yaw_groups=(("cabinet",),),
    yaw_centers=(0.0,),  # the env draws the cabinet's yaw in +-yaw_range (pi/8) about 0: facing the robot
    description="grasp a cabinet drawer's handle bar and pull the drawer open (built in code)",
)
