"""PushCube-v1: push the cube along +x into the goal region with closed fingers."""

from __future__ import annotations

from msgbench.frames import EE_FRAME
from msgbench.tasks.env import actor
from msgbench.tasks.motion import GRIPPER_CLOSED, Motion
from msgbench.tasks.spec import Skill, TaskSpec

HALF = 0.02  # cube half size
BEHIND = 0.05  # TCP start of the push, behind the cube centre along -x
PUSH_Z = 0.02  # TCP height while pushing: the cube's centre height


def expert(m: Motion) -> None:
    cube, goal = m.pose("obj"), m.pose("goal_region")
    m.gripper = GRIPPER_CLOSED  # closed fingers make a flat pusher; they close on the way
    # Reach: above the point behind the cube, then straight down so nothing brushes it.
    start = m.target.clone()
    start[:, 0] = cube[:, 0] - BEHIND
    start[:, 1] = cube[:, 1]
    start[:, 2] = PUSH_Z + 0.04
    m.move_to(start)
    start[:, 2] = PUSH_Z
    m.move_to(start, settle=1)
    m.next_skill()
    # Push: the goal region lies on +x from the cube; stop with the cube near its centre.
    end = start.clone()
    end[:, 0] = goal[:, 0] - HALF - 0.01
    m.move_to(end, lin_speed=0.01, settle=2)


SPEC = TaskSpec(
    name="PushCube",
    env_id="PushCube-v1",
    max_episode_steps=75,
    objects=("obj", "goal_region"),
    frame_readers={"cube": actor("obj"), "goal": actor("goal_region")},
    skills=(Skill("reach", (EE_FRAME, "cube")), Skill("push", ("cube", "goal"))),
    expert=expert,
    spawn_groups=(("obj", "goal_region"),),
    spawn_center=(0.0, 0.0),
    description="push the cube into the goal region on the table",
)
