"""msgbench's own ManiSkill envs, built from primitives in code (no downloaded assets).

Importing this package registers them with ManiSkill's ``register_env``.
"""

from msgbench.tasks.custom.open_drawer import OpenDrawerEnv
from msgbench.tasks.custom.turn_tap import TurnTapEnv

__all__ = ["OpenDrawerEnv", "TurnTapEnv"]
