"""PickCube-v1: grasp the cube, carry it to the goal point."""

from __future__ import annotations

from msgbench.frames import EE_FRAME
from msgbench.tasks.env import actor
from msgbench.tasks.experts import grasp_pose
from msgbench.tasks.motion import DEMO_STYLES, Motion
from msgbench.tasks.spec import Skill, TaskSpec


def expert(m: Motion) -> None:
    u = m.unwrapped
    grasp = grasp_pose(m, u.cube)
    m.grasp(grasp)
    m.next_skill()
    m.source_lift()  # the planner style carries straight to the goal
    goal = m.pose("goal_site")
    target = m.target.clone()
    target[:, :3] = goal[:, :3]
    m.move_to(target, lin_speed=0.01, settle=10)


SPEC = TaskSpec(
    name="PickCube",
    env_id="PickCube-v1",
    max_episode_steps=100,
    objects=("cube", "goal_site"),
    frame_readers={"cube": actor("cube"), "goal": actor("goal_site")},
    skills=(Skill("grasp", (EE_FRAME, "cube")), Skill("carry", ("cube", "goal"))),
    expert=expert,
    demo_styles=DEMO_STYLES,  # its carry skill starts with Motion.source_lift
    spawn_groups=(("cube",), ("goal_site",)),
    spawn_center=(0.0, 0.0),
    size_attrs=("cube_half_size",),
    description="pick the cube and carry it to a goal point in the air",
)
