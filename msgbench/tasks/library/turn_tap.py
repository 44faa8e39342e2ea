"""TurnTap-v1 (msgbench's own env): grasp the tap's lever, turn it about the spindle."""

from __future__ import annotations

import math

import numpy as np
import torch

import msgbench.geometry as g
from msgbench.frames import EE_FRAME
from msgbench.tasks.env import actor
from msgbench.tasks.library.open_drawer import DOWN, axes, facing_grasp, offset_along
from msgbench.tasks.motion import GRIPPER_CLOSED, Motion, world_pose
from msgbench.tasks.spec import Skill, TaskSpec

TURN = np.pi / 3 + 0.2  # rad; success needs the env's success_angle (pi/3)
ARC_STEP = math.radians(5)  # one waypoint per 5 degrees of the arc


def rotate_about(pose: torch.Tensor, point: torch.Tensor, axis: torch.Tensor, angle: float) -> torch.Tensor:
    """pose (1, 7) rotated by angle about the world line through point (3,) along axis (3,)."""
    q = g.quat_exp((axis * angle).reshape(1, 3))
    p = point + g.quat_rotate(q, pose[:, :3] - point)
    return g.make_pose(p, g.quat_mul(q, pose[:, 3:]))


def expert(m: Motion) -> None:
    u = m.unwrapped
    handle = m.pose("handle_link")
    # top-down, fingers closing across the lever bar (its local y)
    grasp = facing_grasp(m, DOWN, axes(handle)[:, 1], handle[0, :3])
    m.move_to(offset_along(grasp, DOWN, -0.08), lin_speed=0.015, settle=3)
    m.move_to(grasp, lin_speed=0.006, settle=2)
    m.set_gripper(GRIPPER_CLOSED, steps=8)
    m.next_skill()
    # follow the arc: rotate the whole grasp pose about the joint axis (its frame's x), which
    # keeps the TCP at the handle's radius from the axis and the fingers across the bar
    joint = world_pose(u.handle_link.joint.get_global_pose())
    axis, point = axes(joint)[:, 0], joint[:, :3]
    start, left = m.target.clone(), TURN - float(u.joint_qpos[0])
    n = max(1, math.ceil(left / ARC_STEP))
    for i in range(1, n + 1):
        m.move_to(rotate_about(start, point, axis, left * i / n), lin_speed=0.006, ang_speed=0.05)
    m.hold(6)


SPEC = TaskSpec(
    name="TurnTap",
    env_id="TurnTap-v1",
    max_episode_steps=120,
    objects=("handle_link", "tap"),
    frame_readers={"handle": actor("handle_link")},
    skills=(Skill("grasp", (EE_FRAME, "handle")), Skill("turn", (EE_FRAME, "handle"))),
    expert=expert,
    spawn_groups=(("tap",),),
    spawn_center=(0.05, 0.12),
    yaw_groups=(("tap",),),
    yaw_centers=(0.0,),  # the env draws the tap's yaw in +-yaw_range (pi/8) about 0: lever at the robot
    description="grasp a tap's lever and turn it about its spindle (built in code)",
)
