"""LiftPegUpright-v1: grasp the lying peg at its middle, pitch it upright, stand it up."""

from __future__ import annotations

import math

import torch

import msgbench.geometry as g
from msgbench.frames import EE_FRAME
from msgbench.tasks.env import actor
from msgbench.tasks.experts import grasp_pose
from msgbench.tasks.motion import DEMO_STYLES, GRIPPER_OPEN, Motion
from msgbench.tasks.spec import Skill, TaskSpec

HALF_LENGTH = 0.12  # the env's peg_half_length: an upright peg's centre height
# Hand tilt from top-down at the grasp, pointing away from the robot. After the 90-degree
# pitch back the hand points towards the robot, TILT below horizontal: a level hand there has
# no IK solution, and a larger tilt at the grasp pushes joint 6 onto its limit.
TILT = math.radians(30)
STAND_X = -0.1  # world x where the peg is stood up: close to the robot, well within reach


def expert(m: Motion) -> None:
    u = m.unwrapped
    # The peg always lies along world x. Grasp it at the middle, so gravity puts no torque
    # on the grasp and the peg cannot pivot in the fingers.
    approach = (math.sin(TILT), 0.0, -math.cos(TILT))
    grasp = grasp_pose(m, u.peg, approaching=approach, center=m.pose("peg")[0, :3].numpy())
    m.grasp(grasp)
    m.next_skill()
    m.source_lift(0.04)  # off the table before turning
    # Pitch the hand back by 90 degrees about world y, so the peg turns vertical (pitching
    # forward would need joint 6 past its limit), while carrying it towards the robot, where
    # the backward-pointing hand is within reach, high enough for the peg to clear the table.
    pitch_back = g.quat_exp(torch.tensor([[0.0, math.pi / 2, 0.0]], dtype=torch.float64))
    upright = m.target.clone()
    upright[:, 0] = STAND_X
    upright[:, 2] = HALF_LENGTH + 0.03
    upright[:, 3:] = g.quat_mul(pitch_back, upright[:, 3:])
    m.move_to(upright, settle=5)
    # Lower until the peg's centre is just above its standing height, then let go.
    drop = float(m.pose("peg")[0, 2]) - (HALF_LENGTH + 0.003)
    m.move_by((0.0, 0.0, -drop), lin_speed=0.006, settle=3)
    m.set_gripper(GRIPPER_OPEN, steps=8)


SPEC = TaskSpec(
    name="LiftPegUpright",
    env_id="LiftPegUpright-v1",
    max_episode_steps=130,
    objects=("peg",),
    frame_readers={"peg": actor("peg")},
    skills=(Skill("grasp", (EE_FRAME, "peg")), Skill("upright", (EE_FRAME, "peg"))),
    expert=expert,
    demo_styles=DEMO_STYLES,  # its carry skill starts with Motion.source_lift
    spawn_groups=(("peg",),),
    spawn_center=(0.0, 0.0),
    description="grasp a lying peg and stand it upright on the table",
)
