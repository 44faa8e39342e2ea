"""The receding-horizon rollout loop: a Policy drives a ManiSkill env to success.

Batch-first: every tensor carries the env dimension B (1 on the CPU, many under
``physx_cuda``), and each env has its own skill index, skill clock and held frames.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
import torch

import msgbench.geometry as g
from msgbench.policy.api import Chunk, Policy
from msgbench.tasks.env import root_pose, tcp_pose
from msgbench.tasks.motion import DTYPE, GRIPPER_OPEN
from msgbench.tasks.spec import EE_FRAME, TaskSpec

EVAL_SEED_START = 10_000  # evaluation episodes
VAL_SEED_START = 5_000  # validation episodes for tuning; demos use seeds from 0
FRAME_RULES = ("skill_start", "every_chunk")


class FrameSource(Protocol):
    """Where object frame poses come from: the simulator, or a perception module."""

    def reset(self, env, spec: TaskSpec) -> None: ...

    def read(self, env, names: Sequence[str]) -> dict[str, torch.Tensor]:
        """World poses (B, 7) float64 of the named object frames (never "EE")."""
        ...


class SimFrameSource:
    """Ground-truth frames from the simulator, through the spec's frame readers."""

    def __init__(self) -> None:
        self.spec: TaskSpec | None = None

    def reset(self, env, spec: TaskSpec) -> None:
        self.spec = spec

    def read(self, env, names: Sequence[str]) -> dict[str, torch.Tensor]:
        return {n: self.spec.frames[n](env).to(DTYPE) for n in names}


@dataclasses.dataclass
class RolloutConfig:
    """Options of the loop. skill_timeouts: per-skill step budgets (None: no timeout)."""

    exec_horizon: int = 8
    switch_threshold: float = 0.95
    frames: str = "skill_start"
    skill_timeouts: Sequence[int] | None = None
    stop_on_success: bool = True
    max_steps: int | None = None
    record_objects: bool = False  # traces: world poses of the skills' frames at every step
    record_chunks: bool = False  # traces: every predicted chunk (poses, gripper, progress)
    record_scene: bool = False  # traces: every body's mesh once, and its world pose at every step
    record_camera: bool = False  # traces: a camera image at every step (needs a render-capable env)

    def __post_init__(self) -> None:
        if self.frames not in FRAME_RULES:
            raise ValueError(f"frames must be one of {FRAME_RULES}, got {self.frames!r}")
        if self.exec_horizon < 1:
            raise ValueError(f"exec_horizon must be >= 1, got {self.exec_horizon}")


@dataclasses.dataclass
class Episode:
    """One evaluation episode (B=1 view of the batch; see run_episode).

    Attributes:
        seed: reset seed. success: ManiSkill's own info["success"], at any step.
        steps: env steps taken. wall_time: seconds.
        skill_timeouts: skill ids whose timeout fired, in order.
        trajectory: (steps + 1, 7) executed world TCP poses.
        gripper: (steps,) executed gripper commands. skill: (steps,) skill id per step.
        calls: step index of each policy call. diagnostics: each call's Chunk.diagnostics.
        objects: with ``record_objects``, frame name -> (steps + 1, 7) world poses of the
            frames the skills use, read through the spec's frame readers; else None.
        chunks: with ``record_chunks``, each call's Chunk (poses (B, T_p, 7), gripper and
            progress (B, T_p); its diagnostics stay in ``diagnostics``); else None.
        scene_meshes: with ``record_scene``, body name -> {"vertices" (V, 3) float32 in
            the body's frame, "faces" (F, 3) int32, "color" (4,) float32 rgba}, read once
            after the reset (:func:`msgbench.tasks.scene_meshes.scene_meshes`); else None.
        scene_poses: with ``record_scene``, body name -> (steps + 1, 7) float64 world
            poses, after the reset and after every step; else None.
        camera: with ``record_camera``, (H, W, 3) uint8 images, after the reset and after
            every step; else None.
    """

    seed: int
    success: bool
    steps: int
    wall_time: float
    skill_timeouts: list[int]
    trajectory: torch.Tensor
    gripper: torch.Tensor
    skill: torch.Tensor
    calls: list[int]
    diagnostics: list[dict[str, Any]]
    objects: dict[str, torch.Tensor] | None = None
    chunks: list[Chunk] | None = None
    scene_meshes: dict[str, dict[str, Any]] | None = None
    scene_poses: dict[str, torch.Tensor] | None = None
    camera: list[Any] | None = None

    def summary(self) -> dict[str, Any]:
        return dict(seed=self.seed, success=self.success, steps=self.steps,
                    wall_time=self.wall_time, skill_timeouts=list(self.skill_timeouts))


def _frame_names(spec: TaskSpec) -> list[str]:
    return [f for f in spec.frames if any(f in s.frames for s in spec.skills)]


def run_episode(spec: TaskSpec, env, policy: Policy, seed: int, config: RolloutConfig | None = None,
                frame_source: FrameSource | None = None) -> Episode:
    """Reset ``env`` with ``seed`` and run ``policy`` with a receding horizon.

    Each call predicts T_p poses, of which the first ``exec_horizon`` are executed through
    ``pd_ee_pose``. A skill ends when the composed progress at the last executed element
    passes ``switch_threshold``, or when its timeout fires (recorded in the episode).
    """
    config = config or RolloutConfig()
    source = frame_source or SimFrameSource()
    max_steps = config.max_steps or spec.max_episode_steps
    t0 = time.perf_counter()
    env.reset(seed=seed)
    policy.reset()
    source.reset(env, spec)
    names = _frame_names(spec)
    root = root_pose(env)
    ee = tcp_pose(env)
    B = ee.shape[0]
    skill = torch.zeros(B, dtype=torch.long)
    skill_clock = torch.zeros(B, dtype=torch.long)
    held = {EE_FRAME: ee.clone(), **source.read(env, names)}
    grip = torch.full((B,), GRIPPER_OPEN, dtype=DTYPE)
    success = torch.zeros(B, dtype=torch.bool)
    traj, grips, skills, calls, diags, timeouts = [ee], [], [], [], [], []
    objects = {n: [spec.frames[n](env).to(DTYPE)] for n in names} if config.record_objects else None
    chunks = [] if config.record_chunks else None
    meshes = scene = camera = None
    if config.record_scene or config.record_camera:
        from msgbench.tasks import scene_meshes as sm
    if config.record_scene:
        meshes = sm.scene_meshes(env)
        scene = {n: [p] for n, p in sm.scene_poses(env, list(meshes)).items()}
    if config.record_camera:
        camera = [sm.camera_image(env)]
    steps, ended = 0, False
    last = spec.n_skills - 1
    while steps < max_steps and not (config.stop_on_success and bool(success.all())):
        if config.frames == "every_chunk":
            held.update(source.read(env, names))
        chunk = policy.predict(ee, dict(held), grip, skill=skill.clone())
        calls.append(steps)
        diags.append(chunk.diagnostics)
        if chunks is not None:
            chunks.append(dataclasses.replace(chunk, diagnostics={}))
        n_exec = min(config.exec_horizon, chunk.poses.shape[1], max_steps - steps)
        # one batched conversion per chunk, not per step
        actions = g.pose_to_ee_action(chunk.poses[:, :n_exec].to(DTYPE), root[:, None],
                                      gripper=chunk.gripper[:, :n_exec].to(DTYPE)).to(torch.float32)
        for i in range(n_exec):
            grip = chunk.gripper[:, i].to(DTYPE)
            _, _, terminated, truncated, info = env.step(actions[:, i])
            steps += 1
            skill_clock += 1
            ee = tcp_pose(env)
            traj.append(ee)
            if objects is not None:
                for name, poses in objects.items():
                    poses.append(spec.frames[name](env).to(DTYPE))
            if scene is not None:
                for name, pose in sm.scene_poses(env, list(scene)).items():
                    scene[name].append(pose)
            if camera is not None:
                camera.append(sm.camera_image(env))
            grips.append(grip)
            skills.append(skill.clone())
            success |= torch.as_tensor(info["success"]).reshape(B).bool()
            ended = bool(torch.as_tensor(truncated).any())  # the env's own time limit
            if ended or (config.stop_on_success and bool(success.all())):
                break
        if ended:
            break
        # skill switching on the composed progress at the last executed element
        p = chunk.progress[:, n_exec - 1]
        done = p >= config.switch_threshold
        if config.skill_timeouts is not None:
            budget = torch.as_tensor([config.skill_timeouts[int(k)] for k in skill])
            fired = (skill_clock >= budget) & ~done & (skill < last)  # the last skill ends with the episode
            timeouts.extend(int(k) for k in skill[fired])
            done |= fired
        advance = done & (skill < last)
        if bool(advance.any()):
            skill = skill + advance.long()
            skill_clock[advance] = 0
            fresh = {EE_FRAME: ee, **source.read(env, names)}
            for name, pose in fresh.items():
                held[name] = torch.where(advance[:, None], pose, held[name])
    wall = time.perf_counter() - t0
    return Episode(
        seed=seed, success=bool(success[0]), steps=steps, wall_time=wall, skill_timeouts=timeouts,
        trajectory=torch.stack(traj, 1)[0],
        gripper=torch.stack(grips, -1)[0] if grips else torch.zeros(0),
        skill=torch.stack(skills, -1)[0] if skills else torch.zeros(0, dtype=torch.long),
        calls=calls, diagnostics=diags,
        objects=None if objects is None else {n: torch.stack(p, 1)[0] for n, p in objects.items()},
        chunks=chunks, scene_meshes=meshes, camera=camera,
        scene_poses=None if scene is None else {n: torch.as_tensor(np.stack(p)) for n, p in scene.items()},
    )
