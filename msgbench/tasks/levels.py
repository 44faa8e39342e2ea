"""Named variation levels: harder versions of each task, in one table.

A level is a set of variation options (:mod:`msgbench.tasks.variation`) over the task's
own: ``spawn_scale`` widens the spawn area, ``yaw_scale`` the objects' yaw range. A suite
picks one per task (``tasks: [{name: PickCube, level: wide}]``) and it applies to the
demos and to the evaluation alike: the task is harder, not an out-of-distribution test
(the options enter the demo key through the task's variation). ``default`` is the task as
it is, with no options, so every key made without a level stays as it was.

Levels go in order, easiest first (:data:`LEVEL_ORDER`); ``benchmarks/calibrate_levels.py``
picks per task the first whose object-frame success on validation seeds lies in the band
that separates methods. A task has only the levels its expert still solves
(``python benchmarks/level_experts.py``; the rates are in docs/tasks.md).
"""

from __future__ import annotations

from typing import Any

DEFAULT = "default"
LEVEL_ORDER = (DEFAULT, "wide", "wider")
LEVEL_SEP = "@"  # PickCube@wide: a task at a level, in tables, on the command line and in a suite

# task -> level -> variation options. Tasks not named here have the default level only.
LEVELS: dict[str, dict[str, dict[str, Any]]] = {
    # Each level's expert success (demos recorded from seed 0, kept / tried) is in the comment;
    # a level the expert solves in fewer than 85 % of the scenes is left out (level_experts.py).
    # cabinet xy +-5 cm about its centre, yaw +-22.5 deg: x1.5 (30/34). Its expert fails more
    # often beyond: x2 spawn with x1.5 yaw 30/36, x2 spawn with x2 yaw 23/30 (seeds 0..29)
    "OpenDrawer": {"wide": {"spawn_scale": 1.5, "yaw_scale": 1.5}},
    # tap xy +-5 cm, yaw +-22.5 deg: x2 is +-10 cm, +-45 deg (30/30); x3 +-15 cm, +-67.5 deg (30/33)
    "TurnTap": {"wide": {"spawn_scale": 2.0, "yaw_scale": 2.0},
                "wider": {"spawn_scale": 3.0, "yaw_scale": 3.0}},
    # cube and goal xy +-10 cm each: x1.5 (30/30), x2 (30/33); the cube's yaw is a full turn already
    "PickCube": {"wide": {"spawn_scale": 1.5},
                 "wider": {"spawn_scale": 2.0}},
    # cube A up to 20 cm x 30 cm from the centre: x1.25 (30/33); x1.5 is 30/36; a full-turn yaw
    "StackCube": {"wide": {"spawn_scale": 1.25}},
    # peg (and the box with it) +-10 cm x +-15 cm, the box's yaw +-22.5 deg: x1.25 spawn and
    # x2 yaw (30/33), x1.5 and x2 (30/34); x1.5 spawn with x3 yaw is 10/13
    "PegInsertionSide": {"wide": {"spawn_scale": 1.25, "yaw_scale": 2.0},
                         "wider": {"spawn_scale": 1.5, "yaw_scale": 2.0}},
    # charger (and the receptacle with it) x in -10..-2.6 cm, y +-20 cm, the receptacle's yaw
    # +-22.5 deg: x1.25 spawn and x2 yaw (30/32), x1.5 and x3 (30/33); the default is 30/31
    "PlugCharger": {"wide": {"spawn_scale": 1.25, "yaw_scale": 2.0},
                    "wider": {"spawn_scale": 1.5, "yaw_scale": 3.0}},
}


class UnknownLevelError(ValueError):
    """A level the task does not have; the message lists the ones it has."""


def task_levels(task: str) -> dict[str, dict[str, Any]]:
    """The task's levels in order, ``default`` (no options) first: name -> variation options."""
    own = LEVELS.get(task, {})
    unknown = set(own) - set(LEVEL_ORDER)
    if unknown:
        raise ValueError(f"task {task}: levels {sorted(unknown)} are not in LEVEL_ORDER {LEVEL_ORDER}")
    return {DEFAULT: {}, **{name: dict(own[name]) for name in LEVEL_ORDER if name in own}}


def level_options(task: str, level: str) -> dict[str, Any]:
    """The variation options of ``level`` of ``task`` ({} for ``default``)."""
    levels = task_levels(task)
    if level not in levels:
        raise UnknownLevelError(f"task {task} has no level {level!r}; its levels: {', '.join(levels)}")
    return levels[level]
