"""PegInsertionSide-v1: grasp the peg near its tail, line it up with the hole, push it in.

A port of ManiSkill's planner solution to waypoints: the same grasp and pre-insert pose,
refinement moves (two suffice here) each followed by a settle so that the next one re-aims
from the peg at rest, then a straight push along the hole axis.
"""

from __future__ import annotations

import math

import torch

import msgbench.geometry as g
from msgbench.frames import EE_FRAME
from msgbench.tasks.env import actor
from msgbench.tasks.experts import carry_target, grasp_pose, raised
from msgbench.tasks.motion import DEMO_STYLES, DTYPE, GRIPPER_CLOSED, Motion, world_pose
from msgbench.tasks.spec import Skill, TaskSpec

X_AXIS = torch.tensor([[1.0, 0.0, 0.0]], dtype=DTYPE)


def hole_pose(env) -> torch.Tensor:
    """(B, 7) world pose of the box's hole: its centre, x along the insertion direction."""
    return world_pose(env.unwrapped.box_hole_pose)


def expert(m: Motion) -> None:
    u = m.unwrapped
    half_length = float(u.peg_half_sizes[0, 0])
    peg = m.pose("peg")
    # Top-down grasp behind the middle, towards the tail, leaving the head free to go in.
    back = max(0.05, half_length / 2 + 0.01)
    center = peg[:, :3] - back * g.quat_rotate(peg[:, 3:], X_AXIS)
    grasp = grasp_pose(m, u.peg, center=center[0].numpy())
    m.move_to(raised(grasp, z=0.05))
    m.move_to(grasp, lin_speed=0.006, settle=2)
    m.set_gripper(GRIPPER_CLOSED, steps=8)
    m.next_skill()
    m.source_lift(0.05, settle=3)  # lift clear of the table; settle so carry_target aims true
    # Pre-insert: the peg on the hole axis, its head 1 cm short of the box face.
    goal = world_pose(u.goal_pose)  # peg pose with its head at the hole centre
    pre = g.compose(goal, _along_x(-(half_length + 0.01)))
    m.move_to(carry_target(m, "peg", pre), lin_speed=0.01, settle=6)
    # Refine: the grasp is compliant, so re-aim from where the peg actually is.
    for _ in range(2):
        m.move_to(carry_target(m, "peg", pre), lin_speed=0.004, ang_speed=0.03, settle=6)
    # Insert straight along the hole axis, a little past the goal.
    axis = g.quat_rotate(goal[:, 3:], X_AXIS)[0]
    m.move_by(tuple((axis * (half_length + 0.01 + 0.02)).tolist()), lin_speed=0.005, settle=5)


def _along_x(x: float) -> torch.Tensor:
    out = g.identity_pose(1, dtype=DTYPE)
    out[:, 0] = x
    return out


SPEC = TaskSpec(
    name="PegInsertionSide",
    env_id="PegInsertionSide-v1",
    max_episode_steps=240,
    objects=("peg", "box"),
    frame_readers={"peg": actor("peg"), "box": actor("box"), "hole": hole_pose},
    skills=(Skill("grasp", (EE_FRAME, "peg")), Skill("insert", ("peg", "hole"))),
    expert=expert,
    demo_styles=DEMO_STYLES,  # its carry skill starts with Motion.source_lift
    spawn_groups=(("peg", "box"),),
    spawn_center=(0.0, -0.16),
    # ManiSkill draws the box's yaw in pi/2 +- pi/8 (the hole's direction) and the peg's in
    # pi/2 +- pi/3, already a third of a turn: only the box's range is widened
    yaw_groups=(("box",),),
    yaw_centers=(math.pi / 2,),
    description="grasp a peg and insert it sideways into the hole of a box",
)
