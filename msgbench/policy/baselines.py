"""The paper's single-frame baselines, as stream choices per skill (docs/design.md, "Frames and skills").

- ``start_frame`` (the paper's "End-Effector Frame"): each skill's source stream alone.
- ``object_frame``: each skill's (first) target stream alone.
- ``acpl``: the target frame re-oriented: origin at the object, z = world z, x towards
  the EE's position at the skill's start.
- ``global``: one world-frame flow per skill, conditioned on the EE pose and the poses
  of all of that skill's frames.

The first two ARE MSG streams used alone, so they share MSG's training cache.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from msgbench.frames import ACPL_PREFIX, EE_FRAME, WORLD_FRAME

if TYPE_CHECKING:  # for annotations only: the policy layer imports nothing of the simulator's
    from msgbench.tasks.spec import TaskSpec

BASELINES = ("start_frame", "object_frame", "acpl", "global")


@dataclasses.dataclass(frozen=True)
class StreamChoice:
    """The stream a policy needs for one skill: its frame and context frames."""

    skill: int
    frame: str
    context: tuple[str, ...] = ()


def _target(frames: tuple[str, ...]) -> str:
    return frames[1] if len(frames) > 1 else frames[0]


def baseline_streams(spec: TaskSpec, baseline: str) -> list[StreamChoice]:
    """One StreamChoice per skill of ``spec`` for ``baseline``."""
    if baseline not in BASELINES:
        raise ValueError(f"unknown baseline {baseline!r}; allowed: {', '.join(BASELINES)}")
    out = []
    for k, skill in enumerate(spec.skills):
        if baseline == "start_frame":
            out.append(StreamChoice(k, skill.stream_frames[0]))
        elif baseline == "object_frame":
            out.append(StreamChoice(k, _target(skill.stream_frames)))
        elif baseline == "acpl":
            target = _target(skill.stream_frames)
            out.append(StreamChoice(k, target if target == EE_FRAME else ACPL_PREFIX + target))
        else:
            out.append(StreamChoice(k, WORLD_FRAME, tuple(skill.stream_frames)))
    return out


def msg_streams(spec: TaskSpec) -> list[list[StreamChoice]]:
    """Every skill's MSG streams, source first."""
    return [[StreamChoice(k, f) for f in skill.stream_frames] for k, skill in enumerate(spec.skills)]
