"""StackPyramid-v1 (ManiSkill): red cube A next to green cube B, blue cube C on top of both.

ManiSkill's success: A within 2*sqrt(2)*half+5 mm (xy) of B; C above both A and B
(|dz| > 2 cm, xy within the same radius of each); A and C static and released.
"""

from __future__ import annotations

import math

import torch

import msgbench.geometry as g
from msgbench.frames import EE_FRAME
from msgbench.tasks.env import actor
from msgbench.tasks.library.open_drawer import DOWN, facing_grasp
from msgbench.tasks.motion import DTYPE, GRIPPER_CLOSED, GRIPPER_OPEN, Motion
from msgbench.tasks.spec import Skill, TaskSpec

HALF = 0.02  # cube half size (m)
GAP = 0.004  # between A and B once placed
CARRY_Z = 0.12  # TCP height while carrying (m), clear of every cube
FINGER_REACH = 0.05  # cube centre to an open finger's outer face, along the closing axis (m)
SAFE = 0.045  # finger-to-cube-centre distance that clears a neighbour (its half diagonal + margin)


def yaw(pose: torch.Tensor) -> float:
    """Yaw (rad) of a pose whose rotation is about z only (the cubes lie flat)."""
    return 2.0 * math.atan2(float(pose[0, 6]), float(pose[0, 3]))


def wrap_quarter(angle: float) -> float:
    """angle wrapped into [-pi/4, pi/4): a cube looks the same every quarter turn."""
    return (angle + math.pi / 4) % (math.pi / 2) - math.pi / 4


def z_turn(angle: float) -> torch.Tensor:
    """(1, 4) quaternion of a turn by angle about world z."""
    return g.quat_exp(torch.tensor([[0.0, 0.0, angle]], dtype=DTYPE))


def turned(pose: torch.Tensor, angle: float) -> torch.Tensor:
    """pose with its rotation turned by angle about world z, position kept."""
    return g.make_pose(pose[:, :3], g.quat_mul(z_turn(angle), pose[:, 3:]))


def clear_grasp(m: Motion, name: str) -> torch.Tensor:
    """Top-down grasp of cube ``name`` across whichever of its two horizontal axes leaves the
    open fingers (~5 cm either side of its centre) farther from the other cubes; on a tie,
    the one nearer the current wrist rotation."""
    cube = m.pose(name)
    others = [m.pose(n)[0, :2] for n in ("cubeA", "cubeB", "cubeC") if n != name]
    cube_axes = g.quat_to_matrix(cube[:, 3:])[0].T[:2]  # its local x and y, in world

    def clearance(axis: torch.Tensor) -> float:
        fingers = [cube[0, :2] + s * FINGER_REACH * axis[:2] for s in (1.0, -1.0)]
        return min(float((f - o).norm()) for f in fingers for o in others)

    grasps = [facing_grasp(m, DOWN, ax, cube[0, :3]) for ax in cube_axes]
    return max(
        zip(grasps, cube_axes),
        key=lambda ga: (min(clearance(ga[1]), SAFE), -float(g.quat_angle(ga[0][:, 3:], m.target[:, 3:]))),
    )[0]


def pick(m: Motion, name: str) -> None:
    grasp = clear_grasp(m, name)
    above = grasp.clone()
    above[:, 2] += 0.06
    m.move_to(above, lin_speed=0.015)
    m.move_to(grasp, lin_speed=0.006, settle=2)
    m.set_gripper(GRIPPER_CLOSED, steps=8)


def place(m: Motion, cube_name: str, goal: torch.Tensor, turn: float) -> None:
    """Carry the grasped cube so its centre lands on goal (3,), turned by turn about z, and let go."""
    tcp_to_cube = m.pose(cube_name)[:, :3] - m.tcp()[:, :3]  # the grip's actual offset
    target = turned(m.target, turn)
    target[:, :3] = goal - g.quat_rotate(z_turn(turn), tcp_to_cube)
    target[:, 2] += 0.004  # let go just above the resting height
    up = m.target.clone()
    up[:, 2] = CARRY_Z
    m.move_to(up, lin_speed=0.015)
    hover = target.clone()
    hover[:, 2] = CARRY_Z
    m.move_to(hover, lin_speed=0.015, settle=2)
    m.move_to(target, lin_speed=0.006, settle=3)
    m.set_gripper(GRIPPER_OPEN, steps=6)


def retreat(m: Motion) -> None:
    m.move_by((0.0, 0.0, 0.06), lin_speed=0.015)


def expert(m: Motion) -> None:
    pick(m, "cubeA")
    m.next_skill()
    # A goes beside B, faces aligned with B's. The side: one of B's axes perpendicular to the
    # fingers' closing direction (after the turn), so no finger ends up between A and B;
    # of its two signs, the one whose spot is farther from C (then: nearer A).
    a, b, c = (m.pose(n) for n in ("cubeA", "cubeB", "cubeC"))
    turn = wrap_quarter(yaw(b) - yaw(a))
    closing = g.quat_rotate(z_turn(turn), g.quat_to_matrix(m.tcp()[:, 3:])[:, :, 1])[0]  # TCP y
    b_axes = g.quat_to_matrix(b[:, 3:])[0].T[:2]  # B's local x and y, in world
    side = min(b_axes, key=lambda ax: abs(float(ax @ closing)))
    spots = [b[0, :3] + s * (2 * HALF + GAP) * side for s in (1.0, -1.0)]
    clear_of_c_then_near_a = lambda p: (round(float((p - c[0, :3])[:2].norm()), 2), -float((p - a[0, :3]).norm()))  # noqa: E731
    goal_a = max(spots, key=clear_of_c_then_near_a)
    place(m, "cubeA", goal_a, turn)
    m.next_skill()
    retreat(m)
    pick(m, "cubeC")
    m.next_skill()
    # C on the middle of the A-B pair, one cube higher, faces aligned with B's
    a, b, c = (m.pose(n) for n in ("cubeA", "cubeB", "cubeC"))
    goal_c = (a[0, :3] + b[0, :3]) / 2
    goal_c[2] += 2 * HALF
    place(m, "cubeC", goal_c, wrap_quarter(yaw(b) - yaw(c)))
    retreat(m)
    m.hold(4)


SPEC = TaskSpec(
    name="StackPyramid",
    env_id="StackPyramid-v1",
    max_episode_steps=300,
    objects=("cubeA", "cubeB", "cubeC"),
    frame_readers={"cubeA": actor("cubeA"), "cubeB": actor("cubeB"), "cubeC": actor("cubeC")},
    skills=(
        Skill("graspA", (EE_FRAME, "cubeA")),
        Skill("placeA", ("cubeA", "cubeB")),
        Skill("graspC", (EE_FRAME, "cubeC")),
        Skill("placeC", ("cubeC", "cubeA", "cubeB")),
    ),
    expert=expert,
    spawn_groups=(("cubeA", "cubeB", "cubeC"),),
    spawn_center=(0.0, 0.0),
    size_attrs=("cube_half_size",),
    description="put the red cube beside the green one, then the blue cube on top of both",
)
