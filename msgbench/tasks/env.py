"""Making ManiSkill envs for a TaskSpec, and reading poses from them."""

from __future__ import annotations

from typing import Any

import torch

from msgbench.tasks.motion import DTYPE, world_pose
from msgbench.tasks.spec import EE_FRAME, FrameReader, TaskSpec

CPU_DEFAULTS = dict(
    obs_mode="state",
    control_mode="pd_ee_pose",
    robot_uids="panda",
    sim_backend="physx_cpu",
    render_backend="none",  # the string, not None
)


def make_env(spec: TaskSpec, *, render: bool = False, **overrides: Any):
    """``gym.make`` the task's env on the CPU with ``pd_ee_pose`` control.

    Args:
        spec: the task.
        render: give the env a CPU render backend and ``render_mode="rgb_array"``.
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
    return gym.make(spec.env_id, **kwargs)


def actor(name: str) -> FrameReader:
    """A FrameReader for the env attribute ``name`` (an actor or a link)."""

    def read(env) -> torch.Tensor:
        return world_pose(getattr(env.unwrapped, name))

    read.__name__ = f"pose_of_{name}"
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
    for name, reader in spec.frames.items():
        out[name] = reader(env).to(DTYPE)
    return out


def read_objects(spec: TaskSpec, env) -> dict[str, torch.Tensor]:
    """Every object's world pose now: name -> (B, 7) float64."""
    return {name: world_pose(getattr(env.unwrapped, name)) for name in spec.objects}
