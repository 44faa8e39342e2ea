"""StackCube-v1: grasp cube A from the top, set it on cube B, let go."""

from __future__ import annotations

import torch

from msgbench.frames import EE_FRAME
from msgbench.tasks.env import actor
from msgbench.tasks.experts import grasp_pose
from msgbench.tasks.motion import DEMO_STYLES, GRIPPER_OPEN, Motion
from msgbench.tasks.spec import Skill, TaskSpec

SIDE = 0.04  # cube side length


def expert(m: Motion) -> None:
    u = m.unwrapped
    grasp = grasp_pose(m, u.cubeA)  # fingers close across the cube's faces, yaw-aligned
    m.grasp(grasp)
    m.next_skill()
    # Lift clear of cube B's top (z = 0.04), then carry over it.
    m.source_lift(0.06)
    # Where cube A must go, applied to the TCP as an offset (the grasp may sit off-centre).
    above = m.pose("cubeB")[:, :3] + torch.tensor([0.0, 0.0, SIDE + 0.03], dtype=torch.float64)
    target = m.target.clone()
    target[:, :3] += above - m.pose("cubeA")[:, :3]
    m.move_to(target, settle=3)
    # Re-aim with the settled measurement, then lower to just above contact and let go.
    on = m.pose("cubeB")[:, :3] + torch.tensor([0.0, 0.0, SIDE + 0.003], dtype=torch.float64)
    target = m.target.clone()
    target[:, :3] += on - m.pose("cubeA")[:, :3]
    m.move_to(target, lin_speed=0.006, settle=2)
    m.set_gripper(GRIPPER_OPEN, steps=6)


SPEC = TaskSpec(
    name="StackCube",
    env_id="StackCube-v1",
    max_episode_steps=150,
    objects=("cubeA", "cubeB"),
    frame_readers={"cubeA": actor("cubeA"), "cubeB": actor("cubeB")},
    skills=(Skill("grasp", (EE_FRAME, "cubeA")), Skill("stack", ("cubeA", "cubeB"))),
    expert=expert,
    demo_styles=DEMO_STYLES,  # its carry skill starts with Motion.source_lift
    spawn_groups=(("cubeA", "cubeB"),),
    spawn_center=(0.0, 0.0),
    size_attrs=("cube_half_size",),
    description="pick cube A and stack it on cube B",
)
