"""Colours shared by the recordings, the viewer and the plots: a stream keeps its colour
everywhere (by its place in the skill: source, first target, ...)."""

from __future__ import annotations

STREAM_COLORS = ((230, 120, 20), (30, 110, 220), (40, 170, 60), (170, 60, 200), (200, 40, 60))
COMPOSED_COLOR = (20, 20, 20)
TRAJECTORY_COLOR = (120, 120, 120)
GROUP_STYLES = {"position": "-", "rotation": "--", "gripper": ":"}


def stream_color(f: int) -> tuple[int, int, int]:
    """RGB 0..255 of the stream at place ``f`` of its skill (0: the source)."""
    return STREAM_COLORS[f % len(STREAM_COLORS)]
