"""Making ManiSkill envs for a TaskSpec, and reading poses from them."""

from __future__ import annotations

from typing import Any

import torch

from msgbench.frames import EE_FRAME
from msgbench.tasks.batch import CpuEnvs, GpuEnvs, scene_builds
from msgbench.tasks.motion import DTYPE, world_pose
from msgbench.tasks.scene_variants import SceneOptions, scene_env_id
from msgbench.tasks.spec import FrameReader, TaskSpec
from msgbench.tasks.variation import SpawnScale, Variation, YawScale, scaled_env_id

CPU_DEFAULTS = dict(
    obs_mode="state",
    control_mode="pd_ee_pose",
    robot_uids="panda",
    sim_backend="physx_cpu",
    render_backend="none",  # the string, not None
)


def make_env(spec: TaskSpec, *, render: bool = False, variation: dict | None = None, **overrides: Any):
    """``gym.make`` the task's env on the CPU with ``pd_ee_pose`` control.

    Args:
        spec: the task.
        render: give the env a CPU render backend and ``render_mode="rgb_array"``.
        variation: ``spawn_scale`` / ``yaw_scale`` / ``object_scale`` and scene options (``textured``,
            ``instance``, ``clutter``, ``environment``) over the spec's defaults (see
            :mod:`msgbench.tasks.variation`).
        overrides: extra ``gym.make`` kwargs, applied last.
    """
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers ManiSkill's envs)

    import msgbench.tasks.custom  # noqa: F401  (registers msgbench's own envs)

    kwargs: dict[str, Any] = dict(CPU_DEFAULTS)
    kwargs.update(spec.env_kwargs)
    kwargs["max_episode_steps"] = spec.max_episode_steps
    if render:
        kwargs.update(render_backend="cpu", render_mode="rgb_array")
    kwargs.update(overrides)
    var = Variation.from_options({**spec.variation, **(variation or {})})
    env_id = spec.env_id
    if var.object_scale != 1.0:
        if not spec.size_attrs:
            raise ValueError(f"task {spec.name} has no procedural object size; object_scale must be 1")
        env_id = scaled_env_id(spec.env_id, tuple(spec.size_attrs), var.object_scale)
    if var.changes_scene:
        env_id = scene_env_id(env_id, SceneOptions(tuple(spec.objects), var.textured, var.instance,
                                                   var.clutter, var.environment))
    if var.spawn_scale != 1.0 and not spec.spawn_groups:
        raise ValueError(f"task {spec.name} declares no spawn groups; spawn_scale must be 1")
    if var.yaw_scale != 1.0 and not spec.yaw_groups:
        raise ValueError(f"task {spec.name} declares no yaw groups (its objects' yaw is not drawn from a "
                         "bounded range); yaw_scale must be 1")
    env = gym.make(env_id, **kwargs)
    if var.yaw_scale != 1.0:  # turned about each anchor first, then the spawn area scaled
        env = YawScale(env, spec.yaw_groups, spec.yaw_centers, var.yaw_scale, spec.refresh)
    if var.spawn_scale != 1.0:
        env = SpawnScale(env, spec.spawn_groups, spec.spawn_center, var.spawn_scale, spec.refresh)
    return env


def make_envs(spec: TaskSpec, n: int, *, render: bool = False, variation: dict | None = None, **overrides: Any):
    """``n`` episodes' envs as one batch the rollout drives (``tasks.batch``).

    On ``physx_cpu`` (the default): n single-scene envs, :class:`~msgbench.tasks.batch.CpuEnvs`.
    With ``sim_backend="physx_cuda"`` (in the task's ``env_kwargs`` or ``overrides``): one
    env with ``num_envs=n``, :class:`~msgbench.tasks.batch.GpuEnvs`.

    Raises:
        RuntimeError: ``physx_cuda`` was asked for and torch sees no CUDA device.
    """
    if n < 1:
        raise ValueError(f"make_envs needs n >= 1 envs, got {n}")
    if "reward_mode" not in spec.env_kwargs:  # evaluation reads info["success"], never a reward (5 % of a step)
        overrides = {"reward_mode": "none", **overrides}
    backend = overrides.get("sim_backend", spec.env_kwargs.get("sim_backend", CPU_DEFAULTS["sim_backend"]))
    if backend == "physx_cuda":
        if not torch.cuda.is_available():
            raise RuntimeError(f"task {spec.name}: sim_backend 'physx_cuda' needs a CUDA GPU, and torch sees none "
                               f"(torch {torch.__version__}); use 'physx_cpu' on this machine")
        return GpuEnvs(make_env(spec, render=render, variation=variation, num_envs=n, **overrides))
    with scene_builds():
        return CpuEnvs([make_env(spec, render=render, variation=variation, **overrides) for _ in range(n)])


def actor(name: str) -> FrameReader:
    """A FrameReader for the env attribute ``name`` (an actor or a link)."""

    def read(env) -> torch.Tensor:
        return world_pose(getattr(env.unwrapped, name))

    read.__name__ = f"pose_of_{name}"
    read.actor = name  # which env attribute a perception module must find for this frame
    return read


def tcp_pose(env) -> torch.Tensor:
    """(B, 7) world TCP pose."""
    return world_pose(env.unwrapped.agent.tcp)


def root_pose(env) -> torch.Tensor:
    """(B, 7) world pose of the robot root, the frame of ``pd_ee_pose`` actions."""
    return world_pose(env.unwrapped.agent.robot)


def read_frames(spec: TaskSpec, env) -> dict[str, torch.Tensor]:
    """Every frame's world pose now, EE included: name -> (B, 7) float64."""
    out = {EE_FRAME: tcp_pose(env)}
    for name, reader in spec.frame_readers.items():
        out[name] = reader(env).to(DTYPE)
    return out


def read_objects(spec: TaskSpec, env) -> dict[str, torch.Tensor]:
    """Every object's world pose now: name -> (B, 7) float64."""
    return {name: world_pose(getattr(env.unwrapped, name)) for name in spec.objects}
