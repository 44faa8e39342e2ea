"""Variation knobs for generalisation studies: the spawn-area scale and the object size.

- ``spawn_scale`` s: after each reset, every spawn group (objects that keep their
  relative placement, e.g. a cube and the goal defined from it) is shifted rigidly so
  that its anchor's xy offset from the task's spawn centre is multiplied by s.
  s = 1 leaves ManiSkill's own randomisation untouched; s = 2 doubles the area.
- ``object_scale`` k: the task's size attributes (e.g. PickCube's ``cube_half_size``)
  are multiplied by k before the scene is built, so the env's own placement and
  success checks use the scaled size. Only tasks whose spec names ``size_attrs``
  support it.
- ``textured``, ``instance``, ``clutter``, ``environment``: scene variants for perception
  and transfer studies (object textures, held-out object instances, distractors, table /
  background / lighting); see :mod:`msgbench.tasks.scene_variants`. All off by default.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import torch

SCENE_OPTIONS = ("textured", "instance", "clutter", "environment")


@dataclasses.dataclass(frozen=True)
class Variation:
    spawn_scale: float = 1.0
    object_scale: float = 1.0
    textured: bool = False
    instance: int = 0
    clutter: int = 0
    environment: int = 0

    def __post_init__(self) -> None:
        for name in ("spawn_scale", "object_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"variation {name} must be > 0, got {getattr(self, name)}")
        if not isinstance(self.textured, bool):
            raise ValueError(f"variation textured must be true or false, got {self.textured!r}")
        for name in SCENE_OPTIONS[1:]:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"variation {name} must be an integer >= 0, got {value!r}")

    @property
    def changes_scene(self) -> bool:
        """Whether any scene option (textures, instance, clutter, environment) is set."""
        return bool(self.textured or self.instance or self.clutter or self.environment)

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> Variation:
        unknown = set(options) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            allowed = ", ".join(f.name for f in dataclasses.fields(cls))
            raise ValueError(f"unknown variation options {sorted(unknown)}; allowed: {allowed}")
        return cls(**options)


class SpawnScale(gym.Wrapper):
    """Rescales the spawn area after every reset (see the module docstring)."""

    def __init__(self, env, groups: tuple[tuple[str, ...], ...], center: tuple[float, float], scale: float):
        super().__init__(env)
        self.groups, self.center, self.scale = groups, torch.tensor(center, dtype=torch.float32), scale

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        from mani_skill.utils.structs.pose import Pose

        u = self.env.unwrapped
        for group in self.groups:
            anchor = getattr(u, group[0]).pose.p[:, :2]
            shift = torch.zeros(anchor.shape[0], 3)
            shift[:, :2] = (self.scale - 1.0) * (anchor - self.center)
            for name in group:
                entity = getattr(u, name)
                pose = entity.pose
                moved = Pose.create_from_pq(pose.p + shift, pose.q)
                if hasattr(entity, "set_root_pose"):  # an articulation
                    entity.set_root_pose(moved)
                else:
                    entity.set_pose(moved)
        if u.gpu_sim_enabled:
            u.scene._gpu_apply_all()
        return u.get_obs(), info


_SCALED: dict[tuple[str, tuple[str, ...], float], str] = {}


def scaled_env_id(env_id: str, size_attrs: tuple[str, ...], scale: float) -> str:
    """A registered copy of ``env_id`` whose size attributes are multiplied by ``scale``."""
    key = (env_id, size_attrs, scale)
    if key in _SCALED:
        return _SCALED[key]
    from mani_skill.utils.registration import REGISTERED_ENVS, register_env

    base = REGISTERED_ENVS[env_id]
    cls = base.cls

    class Scaled(cls):
        def _load_scene(self, options):
            for attr in size_attrs:
                setattr(self, attr, getattr(self, attr) * scale)
            super()._load_scene(options)

    Scaled.__name__ = f"{cls.__name__}Scaled"
    name, version = env_id.rsplit("-", 1)
    new_id = f"{name}-msgbench-size{scale:g}-{version}"
    register_env(new_id, max_episode_steps=base.max_episode_steps)(Scaled)
    _SCALED[key] = new_id
    return new_id
