"""PlugCharger-v1: grasp the charger by its base, line its prongs up with the slots, plug in.

Follows ManiSkill's planner solution (a top-down grasp of the base, tilted back, a pre-insert
pose 5 cm out, a straight push), with waypoints and refinement moves that re-aim from the
charger's actual pose, since the slots leave only 0.5 mm of clearance.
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
# The hand leans back from the prongs by TILT, so that when plugged in its front edge stays
# clear of the receptacle's face (the planner uses 15 degrees; 25 also moves the 20 cm wide
# palm away from a receptacle that is close to the charger at grasp time).
TILT = math.radians(25)


def expert(m: Motion) -> None:
    u = m.unwrapped
    base = world_pose(u.charger_base_pose)  # the box behind the prongs
    forward = g.quat_rotate(base[:, 3:], X_AXIS)[0]  # towards the prongs, horizontal
    down = torch.tensor([0.0, 0.0, -1.0], dtype=DTYPE)
    approach = math.sin(TILT) * forward + math.cos(TILT) * down
    grasp = grasp_pose(m, u.charger, approaching=approach.numpy(), center=base[0, :3].numpy())
    # Turn the hand above the receptacle's height, then go straight down, so the fingers
    # cannot sweep into the receptacle on the way.
    m.move_to(raised(grasp, z=0.15))
    m.move_to(raised(grasp, z=0.02), lin_speed=0.015)
    m.move_to(grasp, lin_speed=0.006, settle=2)
    m.set_gripper(GRIPPER_CLOSED, steps=8)
    m.next_skill()
    m.source_lift(0.05, settle=3)  # lift clear of the table; settle so carry_target aims true
    goal = world_pose(u.goal_pose)  # the charger's pose when plugged in
    # Pre-insert 5 cm out on the slot axis, then 2.5 cm out (prong tips ~1 cm short of the
    # face), re-aiming from the charger's actual pose each time.
    m.move_to(carry_target(m, "charger", _out(goal, 0.05)), lin_speed=0.01, settle=8)
    for _ in range(2):
        m.move_to(carry_target(m, "charger", _out(goal, 0.025)), lin_speed=0.004, ang_speed=0.03, settle=8)
    # Re-aim once more with the prong tips 3 mm short of the face, then push in slowly.
    m.move_to(carry_target(m, "charger", _out(goal, 0.019)), lin_speed=0.003, ang_speed=0.02, settle=5)
    m.move_to(carry_target(m, "charger", goal), lin_speed=0.0015, ang_speed=0.02, settle=5)


def refresh(env) -> None:
    """The plugged-in pose the env stores at reset from the receptacle's pose (ManiSkill's
    ``_initialize_episode``), recomputed after a variation moved the receptacle."""
    import sapien
    from transforms3d.euler import euler2quat

    env.goal_pose = env.receptacle.pose * sapien.Pose(q=euler2quat(0, 0, math.pi))


def _out(goal: torch.Tensor, distance: float) -> torch.Tensor:
    """The goal pose backed out of the slots by ``distance`` along the slot axis (goal x)."""
    offset = g.identity_pose(1, dtype=DTYPE)
    offset[:, 0] = -distance
    return g.compose(goal, offset)


SPEC = TaskSpec(
    name="PlugCharger",
    env_id="PlugCharger-v1",
    max_episode_steps=210,
    objects=("charger", "receptacle"),
    frame_readers={"charger": actor("charger"), "receptacle": actor("receptacle")},
    skills=(Skill("grasp", (EE_FRAME, "charger")), Skill("plug", ("charger", "receptacle"))),
    expert=expert,
    demo_styles=DEMO_STYLES,  # its carry skill starts with Motion.source_lift
    # 2: the plugged-in goal follows the receptacle when a variation moves it (``refresh``);
    # demo sets recorded under spawn_scale before had their success checked at the old goal
    expert_version=2,
    spawn_groups=(("charger", "receptacle"),),
    spawn_center=(-0.06, 0.0),
    # ManiSkill draws the receptacle's yaw in pi +- pi/8 and the charger's in +-pi/3, already
    # two thirds of a half turn: only the receptacle's range is widened
    yaw_groups=(("receptacle",),),
    yaw_centers=(math.pi,),
    refresh=refresh,
    description="grasp a charger and plug it into a wall receptacle",
)
