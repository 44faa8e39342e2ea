"""Task specs: everything msgbench knows about one ManiSkill task, in one object.

Adding a task is one new module in ``msgbench/tasks/library/`` that defines ``SPEC``, its
:class:`TaskSpec` (:mod:`msgbench.tasks.registry` registers it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from msgbench.data.demos import demo_key
from msgbench.frames import EE_FRAME

if TYPE_CHECKING:
    import torch

    from msgbench.tasks.motion import Motion

#: Reads one frame's world pose from a ManiSkill env: env -> (B, 7) wxyz, metres.
FrameReader = Callable[[Any], "torch.Tensor"]
#: Drives a reset env to success through a Motion, labelling skills as it goes.
Expert = Callable[["Motion"], None]
#: Recomputes what an env derived from its objects' poses at reset, after a variation moved them.
Refresh = Callable[[Any], None]


@dataclasses.dataclass(frozen=True)
class Skill:
    """One phase of a task. stream_frames: its streams' frames, source first, then target(s)."""

    name: str
    stream_frames: tuple[str, ...]

    def __post_init__(self) -> None:
        if not self.stream_frames:
            raise ValueError(f"skill {self.name!r} needs at least one frame")


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """A registered task.

    Attributes:
        name: msgbench's task name, e.g. "PickCube".
        env_id: the ManiSkill env id, e.g. "PickCube-v1".
        max_episode_steps: the step budget of demos and evaluation episodes.
        objects: the task's objects, whose world poses are stored per demo step.
        frame_readers: frame name -> reader of its world pose. "EE" is implicit.
        skills: the skills in order, each with its stream frames.
        expert: the scripted expert.
        expert_version: bump when the expert changes; part of the demo cache key.
        demo_style: how the expert moves (``motion.DEMO_STYLES``): "planner", straight to
            target-relative poses after a grasp, or "waypoints", through a lift attached to
            the grasped object first, as RLBench's task waypoints (docs/tasks.md); part of
            the demo cache key when not "planner".
        demo_styles: the styles the expert tells apart; a task without a grasped object
            to lift (``Motion.source_lift``) moves the same in every style, so it has only
            "planner", and :meth:`in_style` maps any other style to it (the same demos and key).
        env_kwargs: extra ``gym.make`` kwargs (``robot_uids="panda"`` is always set).
        variation: default variation options (for example ``spawn_scale``).
        description: one line for ``msgbench list tasks``.
        spawn_groups: objects that move together under ``spawn_scale``, anchor first
            (see :mod:`msgbench.tasks.variation`); empty: the knob is not offered.
        spawn_center: world xy (m) about which ``spawn_scale`` scales.
        size_attrs: env attributes multiplied by ``object_scale`` before the scene is built.
        yaw_groups: objects that turn together under ``yaw_scale``, anchor first: the
            anchor's yaw offset from its ``yaw_centers`` entry is scaled and the group turns
            rigidly about the anchor (see :mod:`msgbench.tasks.variation`); empty: the knob
            is not offered.
        yaw_centers: per yaw group, the anchor's nominal yaw (rad): the middle of the yaw
            range the env draws it from.
        refresh: recomputes poses the env stored at reset from its objects' poses
            (PlugCharger's ``goal_pose``), after ``spawn_scale`` or ``yaw_scale`` moved them.
    """

    name: str
    env_id: str
    max_episode_steps: int
    objects: tuple[str, ...]
    frame_readers: Mapping[str, FrameReader]
    skills: tuple[Skill, ...]
    expert: Expert
    expert_version: int = 1
    demo_style: str = "planner"
    demo_styles: tuple[str, ...] = ("planner",)
    env_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    variation: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    description: str = ""
    spawn_groups: tuple[tuple[str, ...], ...] = ()
    spawn_center: tuple[float, float] = (0.0, 0.0)
    size_attrs: tuple[str, ...] = ()
    yaw_groups: tuple[tuple[str, ...], ...] = ()
    yaw_centers: tuple[float, ...] = ()
    refresh: Refresh | None = None

    def __post_init__(self) -> None:
        if len(self.yaw_centers) != len(self.yaw_groups):
            raise ValueError(f"task {self.name}: {len(self.yaw_groups)} yaw groups and {len(self.yaw_centers)} "
                             "yaw centres; give one centre per group")
        known = set(self.frame_readers) | {EE_FRAME}
        for skill in self.skills:
            unknown = [f for f in skill.stream_frames if f not in known]
            if unknown:
                raise ValueError(
                    f"task {self.name}: skill {skill.name!r} uses unknown frames {unknown}; "
                    f"known frames: {sorted(known)}"
                )
        if not self.skills:
            raise ValueError(f"task {self.name} needs at least one skill")
        if self.demo_style not in self.demo_styles:
            raise ValueError(f"task {self.name} has no demo style {self.demo_style!r}; its styles: "
                             f"{', '.join(self.demo_styles)} (TaskSpec.in_style maps the others to 'planner')")

    def in_style(self, style: str) -> TaskSpec:
        """This task with its demos recorded in ``style``, or in the planner's where the
        expert moves the same in both (then the demo key is the planner's too)."""
        return dataclasses.replace(self, demo_style=style if style in self.demo_styles else "planner")

    def demo_key(self, n: int, seed: int) -> str:
        """The content key of this task's ``n`` demos recorded from reset seed ``seed`` on."""
        return demo_key(self.name, self.env_id, self.expert_version, seed, n,
                        dict(self.env_kwargs), dict(self.variation), self.demo_style)

    @property
    def n_skills(self) -> int:
        return len(self.skills)
