"""Waypoint motion for scripted experts in ``pd_ee_pose`` space (no motion planner).

A :class:`Motion` holds the commanded TCP target and gripper. Each move interpolates
the target along a straight line and a slerp, one env step at a time, and every step
is labelled with the current skill id. Experts are plain functions of a Motion.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

import msgbench.geometry as g

# planner: straight to target-relative poses after a grasp (ManiSkill's planner solutions);
# waypoints: a lift attached to the grasped object first, as RLBench's task waypoints
DEMO_STYLES = ("planner", "waypoints")
# RLBench's lifts after the grasp: 20 cm (stack_blocks), 21 (insert_onto_square_peg), 18 (plug_charger)
WAYPOINT_LIFT = 0.2
GRIPPER_OPEN = 1.0
GRIPPER_CLOSED = -1.0
DTYPE = torch.float64


class ExpertBudgetExceeded(RuntimeError):
    """The expert needed more steps than the episode allows."""


def world_pose(entity) -> torch.Tensor:
    """World pose of a ManiSkill actor, link or Pose as (B, 7) float64 wxyz."""
    pose = entity.pose if hasattr(entity, "pose") else entity
    return pose.raw_pose.to(DTYPE).reshape(-1, 7)


class Motion:
    """Drives a reset ManiSkill env (``pd_ee_pose``, B=1) through waypoints.

    Args:
        env: a gym env made by :func:`msgbench.tasks.env.make_env` and reset.
        on_step: called after every env step with this Motion (the demo recorder).
        max_steps: the step budget; a step beyond it raises ExpertBudgetExceeded.
        style: the demo style (:data:`DEMO_STYLES`), read by :meth:`source_lift`.
    """

    def __init__(self, env, on_step: Callable[[Motion], None] | None = None, max_steps: int = 10_000,
                 style: str = "planner"):
        if style not in DEMO_STYLES:
            raise ValueError(f"unknown demo style {style!r}; allowed: {', '.join(DEMO_STYLES)}")
        self.env = env
        self.style = style
        self.unwrapped = env.unwrapped
        self.agent = self.unwrapped.agent
        self.on_step = on_step
        self.max_steps = max_steps
        self.root = world_pose(self.agent.robot)
        self.target = self.tcp()
        self.gripper = GRIPPER_OPEN
        self.skill = 0
        self.skill_ids: list[int] = []
        self.actions: list[np.ndarray] = []
        self.info: dict = {}
        self.last_obs = None

    # ------------------------------------------------------------------ reading
    def tcp(self) -> torch.Tensor:
        """Current TCP pose (1, 7), world."""
        return world_pose(self.agent.tcp)

    def pose(self, name: str) -> torch.Tensor:
        """World pose (1, 7) of the env attribute ``name`` (an actor or link)."""
        return world_pose(getattr(self.unwrapped, name))

    @property
    def n_steps(self) -> int:
        return len(self.actions)

    @property
    def success(self) -> bool:
        s = self.info.get("success", False)
        return bool(s.item() if hasattr(s, "item") else s)

    # ------------------------------------------------------------------ acting
    def step(self) -> None:
        """One env step towards the commanded target and gripper."""
        if self.n_steps >= self.max_steps:
            raise ExpertBudgetExceeded(f"expert exceeded {self.max_steps} steps")
        grip = torch.full((1,), self.gripper, dtype=DTYPE)
        action = g.pose_to_ee_action(self.target, self.root, gripper=grip).to(torch.float32)
        self.last_obs, _, _, _, self.info = self.env.step(action)
        self.actions.append(action[0].numpy().copy())
        self.skill_ids.append(self.skill)
        if self.on_step is not None:
            self.on_step(self)

    def hold(self, steps: int) -> None:
        """Keep the current target for ``steps`` steps (settling after precise moves)."""
        for _ in range(steps):
            self.step()

    def move_to(
        self,
        target: torch.Tensor,
        *,
        lin_speed: float = 0.012,
        ang_speed: float = 0.06,
        settle: int = 0,
        min_steps: int = 1,
    ) -> None:
        """Move the commanded TCP target to ``target`` (1, 7) world.

        Args:
            lin_speed: metres per step along the straight line.
            ang_speed: radians per step along the slerp.
            settle: steps to hold the final target afterwards.
            min_steps: at least this many interpolation steps.
        """
        target = g.check_pose(target.to(DTYPE).reshape(1, 7))
        start = self.target
        dist = float((target[:, :3] - start[:, :3]).norm())
        angle = float(g.quat_angle(start[:, 3:], target[:, 3:]))
        n = max(min_steps, math.ceil(dist / lin_speed), math.ceil(angle / ang_speed))
        for i in range(1, n + 1):
            self.target = g.interpolate(start, target, i / n)
            self.step()
        self.hold(settle)

    def move_by(self, offset_world: tuple[float, float, float], **kwargs) -> None:
        """Translate the commanded target by a world offset (metres), keeping its rotation."""
        target = self.target.clone()
        target[:, :3] += torch.tensor(offset_world, dtype=DTYPE)
        self.move_to(target, **kwargs)

    def set_gripper(self, value: float, steps: int = 10) -> None:
        """Command the gripper (1 open, -1 closed) and hold the pose for ``steps`` steps."""
        self.gripper = float(value)
        self.hold(steps)

    def grasp(self, grasp: torch.Tensor, *, approach: float = 0.05, close_steps: int = 8) -> None:
        """Approach ``grasp`` (1, 7) from ``approach`` metres back along the gripper's own z,
        descend slowly, settle, and close the gripper."""
        back = g.identity_pose(1, dtype=DTYPE)
        back[:, 2] = -approach
        self.move_to(g.compose(grasp, back))
        self.move_to(grasp, lin_speed=0.006, settle=2)
        self.set_gripper(GRIPPER_CLOSED, steps=close_steps)

    def source_lift(self, planner: float = 0.0, *, settle: int = 0) -> None:
        """The move after a grasp, before any target-relative pose: straight up from the
        grasp, a pose fixed in the grasped object's frame at the grasp. ``planner`` metres
        in the planner style (0: none), :data:`WAYPOINT_LIFT` in the waypoint style."""
        height = WAYPOINT_LIFT if self.style == "waypoints" else planner
        if height > 0:
            self.move_by((0.0, 0.0, height), settle=settle)

    def next_skill(self) -> None:
        """Start the next skill: the following steps carry the next skill id."""
        self.skill += 1
