"""Skill segmentation and progress labels.

Within a skill of S actions, the action at index s (0-based) has progress (s + 1) / S:
it reaches exactly 1 at the skill's last action.
"""

from __future__ import annotations

import numpy as np


def spans(skill: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) action index ranges of consecutive skill ids, in order.

    Args:
        skill: (N,) skill id per action; ids must be non-decreasing.
    """
    skill = np.asarray(skill)
    if skill.ndim != 1 or len(skill) == 0:
        raise ValueError(f"skill labels must be a non-empty 1-D array, got shape {skill.shape}")
    if np.any(np.diff(skill) < 0):
        raise ValueError("skill labels must be non-decreasing")
    cuts = np.flatnonzero(np.diff(skill)) + 1
    bounds = [0, *cuts.tolist(), len(skill)]
    return list(zip(bounds[:-1], bounds[1:]))


def progress(skill: np.ndarray) -> np.ndarray:
    """(N,) progress in (0, 1] per action, from skill labels."""
    out = np.empty(len(skill), dtype=np.float64)
    for start, end in spans(skill):
        out[start:end] = np.arange(1, end - start + 1) / (end - start)
    return out


def segment_by_gripper(gripper: np.ndarray, n_skills: int | None = None) -> np.ndarray:
    """Fallback labels for demos from elsewhere: a new skill after each gripper event.

    The skill ends at the action where the gripper command changes sign (the grasp or
    release is the skill's last action).

    Args:
        gripper: (N,) commanded gripper, 1 open, -1 closed.
        n_skills: if given, keep only the first n_skills - 1 events.

    Returns:
        (N,) int skill ids.
    """
    sign = np.sign(np.asarray(gripper, dtype=np.float64))
    events = np.flatnonzero(sign[1:] != sign[:-1]) + 1  # first action with the new command
    if n_skills is not None:
        events = events[: max(n_skills - 1, 0)]
    skill = np.zeros(len(sign), dtype=np.int64)
    for e in events:
        skill[e:] += 1
    return skill


def skill_timeouts(skill_labels: list[np.ndarray], n_skills: int, factor: float = 2.0) -> list[int]:
    """Per-skill step budgets: ``factor`` x the longest demo of each skill."""
    longest = [0] * n_skills
    for labels in skill_labels:
        for start, end in spans(labels):
            k = int(labels[start])
            if k < n_skills:
                longest[k] = max(longest[k], end - start)
    return [max(1, int(np.ceil(factor * n))) for n in longest]
