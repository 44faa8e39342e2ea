"""PlaceSphere-v1: grasp the sphere, drop it into the small bin."""

from __future__ import annotations

import torch

from msgbench.frames import EE_FRAME
from msgbench.tasks.env import actor
from msgbench.tasks.experts import grasp_pose
from msgbench.tasks.motion import DEMO_STYLES, GRIPPER_OPEN, Motion
from msgbench.tasks.spec import Skill, TaskSpec

RADIUS = 0.02  # sphere radius; the bin's inner half-width is the same, so it centres itself
RELEASE_Z = 0.05  # sphere-centre height over the bin origin at release: fingers clear the walls


def expert(m: Motion) -> None:
    u = m.unwrapped
    grasp = grasp_pose(m, u.obj)
    m.grasp(grasp)
    m.next_skill()
    m.source_lift(0.05)  # lift clear of the bin walls (top at z = 0.015)
    for settle in (3, 2):  # carry, then re-aim on the settled sphere position
        over = m.pose("bin")[:, :3] + torch.tensor([0.0, 0.0, RELEASE_Z], dtype=torch.float64)
        target = m.target.clone()
        target[:, :3] += over - m.pose("obj")[:, :3]
        m.move_to(target, settle=settle)
    m.set_gripper(GRIPPER_OPEN, steps=15)  # drop, then wait for the sphere to come to rest


SPEC = TaskSpec(
    name="PlaceSphere",
    env_id="PlaceSphere-v1",
    max_episode_steps=120,
    objects=("obj", "bin"),
    frame_readers={"sphere": actor("obj"), "bin": actor("bin")},
    skills=(Skill("grasp", (EE_FRAME, "sphere")), Skill("place", ("sphere", "bin"))),
    expert=expert,
    demo_styles=DEMO_STYLES,  # its carry skill starts with Motion.source_lift
    spawn_groups=(("obj", "bin"),),
    spawn_center=(-0.075, 0.0),
    description="pick the sphere and place it in the bin",
)
