"""Variation knobs for generalisation studies: the spawn-area scale, the yaw range and
the object size.

- ``spawn_scale`` s: after each reset, every spawn group (objects that keep their
  relative placement, e.g. a cube and the goal defined from it) is shifted rigidly so
  that its anchor's xy offset from the task's spawn centre is multiplied by s.
  s = 1 leaves ManiSkill's own randomisation untouched; s = 2 doubles the area.
- ``yaw_scale`` r: after each reset (before ``spawn_scale``), every yaw group is turned
  rigidly about its anchor's position, about world z, so that the anchor's yaw offset
  from the group's nominal yaw (``TaskSpec.yaw_centers``) is multiplied by r: an env that
  draws a yaw in +-22.5 degrees then gives +-45 at r = 2. Offered by tasks that draw a
  yaw from a bounded range (a full-turn yaw, as of the cubes, has nothing to widen).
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

import msgbench.geometry as g

SCENE_OPTIONS = ("textured", "instance", "clutter", "environment")


@dataclasses.dataclass(frozen=True)
class Variation:
    spawn_scale: float = 1.0
    object_scale: float = 1.0
    textured: bool = False
    instance: int = 0
    clutter: int = 0
    environment: int = 0
    yaw_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ("spawn_scale", "object_scale", "yaw_scale"):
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


def _set_pose(entity, p: torch.Tensor, q: torch.Tensor) -> None:
    from mani_skill.utils.structs.pose import Pose

    pose = Pose.create_from_pq(p, q)
    if hasattr(entity, "set_root_pose"):  # an articulation
        entity.set_root_pose(pose)
    else:
        entity.set_pose(pose)


def _finish(env, refresh) -> Any:
    """After objects were moved: the env's derived poses recomputed, GPU state applied, the
    observation read again."""
    u = env.unwrapped
    if refresh is not None:
        refresh(u)
    if u.gpu_sim_enabled:
        u.scene._gpu_apply_all()
    return u.get_obs()


def yaw_of(q: torch.Tensor) -> torch.Tensor:
    """(B,) yaw (rad) of (B, 4) wxyz quaternions that turn about z only (objects lying flat)."""
    return 2.0 * torch.atan2(q[:, 3], q[:, 0])


class SpawnScale(gym.Wrapper):
    """Rescales the spawn area after every reset (see the module docstring)."""

    def __init__(self, env, groups: tuple[tuple[str, ...], ...], center: tuple[float, float], scale: float,
                 refresh=None):
        super().__init__(env)
        self.groups, self.center, self.scale = groups, torch.tensor(center, dtype=torch.float32), scale
        self.refresh = refresh

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        u = self.env.unwrapped
        for group in self.groups:
            anchor = getattr(u, group[0]).pose.p[:, :2]
            shift = torch.zeros(anchor.shape[0], 3, device=anchor.device)
            shift[:, :2] = (self.scale - 1.0) * (anchor - self.center.to(anchor.device))
            for name in group:
                pose = getattr(u, name).pose
                _set_pose(getattr(u, name), pose.p + shift, pose.q)
        return _finish(self.env, self.refresh), info


class YawScale(gym.Wrapper):
    """Widens the yaw range after every reset: each group turns rigidly about its anchor's
    position so that the anchor's yaw offset from its nominal yaw is multiplied by
    ``scale`` (see the module docstring)."""

    def __init__(self, env, groups: tuple[tuple[str, ...], ...], centers: tuple[float, ...], scale: float,
                 refresh=None):
        super().__init__(env)
        if len(groups) != len(centers):
            raise ValueError(f"{len(groups)} yaw groups and {len(centers)} yaw centres")
        self.groups, self.centers, self.scale, self.refresh = groups, tuple(centers), scale, refresh

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        u = self.env.unwrapped
        for group, center in zip(self.groups, self.centers):
            anchor = getattr(u, group[0]).pose
            offset = yaw_of(anchor.q) - center
            offset = torch.atan2(torch.sin(offset), torch.cos(offset))  # into (-pi, pi]
            omega = torch.zeros(offset.shape[0], 3, dtype=offset.dtype, device=offset.device)
            omega[:, 2] = (self.scale - 1.0) * offset
            turn = g.quat_exp(omega)  # about world z
            pivot = anchor.p.clone()
            for name in group:
                pose = getattr(u, name).pose
                _set_pose(getattr(u, name), pivot + g.quat_rotate(turn, pose.p - pivot), g.quat_mul(turn, pose.q))
        return _finish(self.env, self.refresh), info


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
