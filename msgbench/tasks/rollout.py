"""The receding-horizon rollout loop: a Policy drives a ManiSkill env to success.

Batch-first: every tensor carries the env dimension B (1 on the CPU, many under
``physx_cuda``), and each env has its own skill index, skill clock and held frames.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any, Protocol

import torch

import msgbench.geometry as g
from msgbench.frames import EE_FRAME, FRAME_RULES
from msgbench.policy.api import EXEC_HORIZON, Chunk, Diagnostics, Policy
from msgbench.tasks import scene_meshes as sm
from msgbench.tasks.batch import CpuEnvs, as_batch
from msgbench.tasks.env import root_pose, tcp_pose
from msgbench.tasks.motion import DTYPE, GRIPPER_OPEN
from msgbench.tasks.spec import TaskSpec

EVAL_SEED_START = 10_000  # evaluation episodes
VAL_SEED_START = 5_000  # validation episodes for tuning; demos use seeds from 0


class FrameSource(Protocol):
    """Where object frame poses come from: the simulator, or a perception module.

    ``envs`` is the batch the rollout drives (``tasks.batch``); ``rows`` the episodes
    (batch rows) to read, so a source keeps per-episode state (a last good frame) that
    does not depend on the other rows.
    """

    def reset(self, envs, spec: TaskSpec) -> None: ...

    def read(self, envs, names: Sequence[str], rows: Sequence[int]) -> dict[str, torch.Tensor]:
        """World poses (len(rows), 7) float64 of the named object frames (never "EE")."""
        ...


class SimFrameSource:
    """Ground-truth frames from the simulator, through the spec's frame readers."""

    def __init__(self) -> None:
        self.spec: TaskSpec | None = None

    def reset(self, envs, spec: TaskSpec) -> None:
        self.spec = spec

    def read(self, envs, names: Sequence[str], rows: Sequence[int] | None = None) -> dict[str, torch.Tensor]:
        envs = as_batch(envs)
        return {n: envs.read(self.spec.frame_readers[n], rows).to(DTYPE) for n in names}


@dataclasses.dataclass
class RolloutConfig:
    """Options of the loop. skill_timeouts: per-skill step budgets (None: no timeout).

    The ``record_*`` flags apply to the episodes ``run_episodes(..., record=)`` names
    (default: every episode of the batch).
    """

    exec_horizon: int = EXEC_HORIZON
    switch_threshold: float = 0.95
    frame_rule: str = FRAME_RULES[0]  # when held object frames are read (msgbench.frames)
    skill_timeouts: Sequence[int] | None = None
    stop_on_success: bool = False  # True: fewer steps, but success at the end is not measured
    max_steps: int | None = None
    record_objects: bool = False  # traces: world poses of the skills' frames at every step
    record_chunks: bool = False  # traces: every predicted chunk (poses, gripper, progress)
    record_scene: bool = False  # traces: every body's mesh once and its world pose at every step (CPU envs)
    record_camera: bool = False  # traces: a camera image at every step (an env made with a render backend)

    def __post_init__(self) -> None:
        if self.frame_rule not in FRAME_RULES:
            raise ValueError(f"frame_rule must be one of {FRAME_RULES}, got {self.frame_rule!r}")
        if self.exec_horizon < 1:
            raise ValueError(f"exec_horizon must be >= 1, got {self.exec_horizon}")


@dataclasses.dataclass
class Episode:
    """One evaluation episode (one row of a batch; see run_episodes).

    Attributes:
        seed: reset seed. success: ManiSkill's own info["success"] at any step ("success
            once", the headline). success_at_end: info["success"] at the episode's last step
            (ManiSkill's other convention); None when the episode stopped at its first success.
        success_step: the number of steps taken when info["success"] first held; None if never.
        steps: env steps taken. wall_time: seconds from the batch's start to this
            episode's end (episodes of one batch share the clock).
        skill_timeouts: skill ids whose timeout fired, in order.
        trajectory: (steps + 1, 7) executed world TCP poses.
        gripper: (steps,) executed gripper commands. skill: (steps,) skill id per step.
        calls: step index of each policy call. diagnostics: each call's Chunk.diagnostics,
            this episode's row (leading dim 1).
        objects: with ``record_objects``, frame name -> (steps + 1, 7) world poses of the
            frames the skills use, read through the spec's frame readers; else None.
        chunks: with ``record_chunks``, each call's Chunk (poses (1, T_p, 7), gripper and
            progress (1, T_p); its diagnostics stay in ``diagnostics``); else None.
        scene_meshes: with ``record_scene``, body name -> {"vertices" (V, 3), "faces" (F, 3),
            "color" (4,)} read once after reset (``tasks.scene_meshes``); else None.
        scene_poses: with ``record_scene``, body name -> (steps + 1, 7) world poses.
        camera: with ``record_camera``, (steps + 1) images (H, W, 3) uint8.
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
    diagnostics: list[Diagnostics | None]
    success_at_end: bool | None = None
    success_step: int | None = None
    objects: dict[str, torch.Tensor] | None = None
    chunks: list[Chunk] | None = None
    scene_meshes: dict | None = None
    scene_poses: dict[str, torch.Tensor] | None = None
    camera: list | None = None

    def summary(self) -> dict[str, Any]:
        return dict(seed=self.seed, success=self.success, success_at_end=self.success_at_end,
                    success_step=self.success_step, steps=self.steps, wall_time=self.wall_time,
                    skill_timeouts=list(self.skill_timeouts))


@dataclasses.dataclass
class LoopTiming:
    """Where a batch's time went (seconds), for the cost estimate (``run.rates``).

    env: in ``envs.step`` (env_steps steps of single envs in all); policy: in
    ``policy.predict``, over ``calls`` calls whose batch sizes sum to ``rows``."""

    env: float = 0.0
    env_steps: int = 0
    policy: float = 0.0
    calls: int = 0
    rows: int = 0


def _frame_names(spec: TaskSpec) -> list[str]:
    return [f for f in spec.frame_readers if any(f in s.stream_frames for s in spec.skills)]


def _row(diagnostics: Diagnostics | None, j: int) -> Diagnostics | None:
    """Row j of a batched call's diagnostics (leading dim kept)."""
    return None if diagnostics is None else diagnostics.rows(slice(j, j + 1))


class _Record:
    """One episode's record as it grows; frozen once the episode ends."""

    def __init__(self, config: RolloutConfig, names: list[str], recorded: bool, env):
        self.names = names
        self.traj, self.grips, self.skills, self.calls, self.diags, self.timeouts = [], [], [], [], [], []
        self.objects = {n: [] for n in names} if recorded and config.record_objects else None
        self.chunks = [] if recorded and config.record_chunks else None
        self.env = env  # its own single-scene env, or None (a GPU batch: no per-body scene)
        self.scene = recorded and config.record_scene and env is not None
        self.cam = recorded and config.record_camera and env is not None
        self.meshes = self.poses = self.images = None
        if self.scene or self.cam:
            self.sm = sm
        if self.scene:
            self.meshes = self.sm.scene_meshes(env)
            self.poses = {name: [] for name in self.meshes}
        if self.cam:
            self.images = []

    def pose(self, ee: torch.Tensor, objects: dict[str, torch.Tensor] | None) -> None:
        """After reset and after every step: the EE (7,), and what is recorded."""
        self.traj.append(ee)
        if self.objects is not None:
            for n in self.names:
                self.objects[n].append(objects[n])
        if self.scene:
            for name, pose in self.sm.scene_poses(self.env, list(self.poses)).items():
                self.poses[name].append(torch.as_tensor(pose, dtype=DTYPE))
        if self.cam:
            self.images.append(self.sm.camera_image(self.env))

    def episode(self, seed: int, success: bool, wall: float, at_end: bool | None, first: int | None) -> Episode:
        return Episode(
            seed=seed, success=success, success_at_end=at_end, success_step=first,
            steps=len(self.grips), wall_time=wall, skill_timeouts=self.timeouts,
            trajectory=torch.stack(self.traj),
            gripper=torch.stack(self.grips) if self.grips else torch.zeros(0),
            skill=torch.stack(self.skills) if self.skills else torch.zeros(0, dtype=torch.long),
            calls=self.calls, diagnostics=self.diags,
            objects=None if self.objects is None else {n: torch.stack(p) for n, p in self.objects.items()},
            chunks=self.chunks, scene_meshes=self.meshes,
            scene_poses=None if self.poses is None else {n: torch.stack(p) for n, p in self.poses.items()},
            camera=self.images,
        )


def run_episodes(spec: TaskSpec, envs, policy: Policy, seeds: Sequence[int], config: RolloutConfig | None = None,
                 frame_source: FrameSource | None = None, record: Sequence[int] | None = None,
                 timing: LoopTiming | None = None) -> list[Episode]:
    """Reset the B envs with ``seeds`` and run ``policy`` on all of them with a receding horizon.

    Each call predicts T_p poses for every env still running, of which the first
    ``exec_horizon`` are executed through ``pd_ee_pose``. An env's skill ends when the
    composed progress at its last executed element passes ``switch_threshold``, or when
    its timeout fires (recorded in the episode). An env ends on success (with
    ``stop_on_success``), at the step budget, or at the env's own time limit; from then on
    it is not stepped and its record is frozen. The batch runs until every env has ended.

    Args:
        envs: a ``tasks.batch`` batch (``make_envs``), or one plain env (B = 1).
        seeds: (B,) reset seeds, one per env; the policy is reset with them, so every
            episode draws its own random numbers and its result does not depend on the batch.
        record: which episodes (indices into ``seeds``) the ``record_*`` flags apply to;
            default all.
        timing: if given, the env and policy seconds of this batch are added to it (one
            LoopTiming can gather several batches).

    Returns:
        One Episode per seed, in order.
    """
    batch = _Batch(spec, envs, policy, seeds, config or RolloutConfig(), frame_source or SimFrameSource(), record,
                   timing if timing is not None else LoopTiming())
    while batch.t < batch.max_steps and bool(batch.active.any()):
        rows = torch.nonzero(batch.active).flatten()
        chunk = batch.predict(rows)
        n_exec = batch.execute(chunk, rows)
        batch.switch_skills(chunk, rows, n_exec)
    return batch.episodes()


class _Batch:
    """The state of a batch of episodes in lockstep, and the loop's three steps: predict a
    chunk for the running envs, execute its first elements, switch skills."""

    def __init__(self, spec: TaskSpec, envs, policy: Policy, seeds: Sequence[int], config: RolloutConfig,
                 source: FrameSource, record: Sequence[int] | None, clocks: LoopTiming):
        self.spec, self.policy, self.config, self.source, self.clocks = spec, policy, config, source, clocks
        self.envs = envs = as_batch(envs)
        self.seeds = seeds = [int(s) for s in seeds]
        B = len(seeds)
        if envs.num_envs != B:
            raise ValueError(f"run_episodes: {B} seeds for a batch of {envs.num_envs} envs")
        self.max_steps = config.max_steps or spec.max_episode_steps
        self.t0 = time.perf_counter()
        envs.reset(seeds)
        policy.reset(seeds)
        source.reset(envs, spec)
        self.names = names = _frame_names(spec)
        everyone = list(range(B))
        self.root = envs.read(root_pose).to(DTYPE)
        self.ee = ee = envs.read(tcp_pose).to(DTYPE)
        self.held = {EE_FRAME: ee.clone(), **{n: p.clone() for n, p in source.read(envs, names, everyone).items()}}
        recorded = set(everyone if record is None else record)
        single = isinstance(envs, CpuEnvs)
        self.recs = [_Record(config, names, b in recorded, envs.locate(b)[0] if single else None) for b in everyone]
        for b, objects in _objects(spec, envs, names, self.recs, everyone).items():
            self.recs[b].pose(ee[b].clone(), objects)
        self.skill = torch.zeros(B, dtype=torch.long)
        self.clock = torch.zeros(B, dtype=torch.long)
        self.grip = torch.full((B,), GRIPPER_OPEN, dtype=DTYPE)
        self.success = torch.zeros(B, dtype=torch.bool)
        self.at_end = torch.zeros(B, dtype=torch.bool)  # info["success"] at each env's latest step
        self.first = torch.zeros(B, dtype=torch.long)  # steps taken at the first success (0: none yet)
        self.active = torch.ones(B, dtype=torch.bool)
        self.wall = torch.zeros(B, dtype=torch.float64)
        self.last = spec.n_skills - 1
        self.t = 0  # envs run in lockstep: every running env has taken t steps

    def predict(self, rows: torch.Tensor) -> Chunk:
        """One policy call for the running envs ``rows`` (their held frames re-read first
        under ``every_chunk``), recorded in their episodes."""
        held, clocks = self.held, self.clocks
        if self.config.frame_rule == "every_chunk":
            for name, pose in self.source.read(self.envs, self.names, rows.tolist()).items():
                held[name][rows] = pose
        tp = time.perf_counter()
        chunk = self.policy.predict(self.ee[rows], {n: p[rows] for n, p in held.items()}, self.grip[rows],
                                    skill=self.skill[rows].clone(), episodes=rows)
        clocks.policy += time.perf_counter() - tp
        clocks.calls += 1
        clocks.rows += len(rows)
        for j, b in enumerate(rows.tolist()):
            rec = self.recs[b]
            rec.calls.append(self.t)
            rec.diags.append(_row(chunk.diagnostics, j))
            if rec.chunks is not None:
                rec.chunks.append(Chunk(poses=chunk.poses[j:j + 1], gripper=chunk.gripper[j:j + 1],
                                        progress=chunk.progress[j:j + 1]))
        return chunk

    def execute(self, chunk: Chunk, rows: torch.Tensor) -> int:
        """Step the envs through the chunk's first elements (at most ``exec_horizon``); an
        env that succeeds (with ``stop_on_success``) or runs out of time stops there and
        its record is frozen. Returns the number of elements executed."""
        config, envs, clocks, active = self.config, self.envs, self.clocks, self.active
        B = len(self.seeds)
        n_exec = min(config.exec_horizon, chunk.poses.shape[1], self.max_steps - self.t)
        # one batched conversion per chunk, not per step
        act = g.pose_to_ee_action(chunk.poses[:, :n_exec].to(DTYPE), self.root[rows][:, None],
                                  gripper=chunk.gripper[:, :n_exec].to(DTYPE)).to(torch.float32)
        actions = act.new_zeros(B, *act.shape[1:])
        actions[rows] = act
        commanded = torch.zeros(B, n_exec, dtype=DTYPE)
        commanded[rows] = chunk.gripper[:, :n_exec].to(DTYPE)
        for i in range(n_exec):
            stepping = torch.nonzero(active).flatten()
            self.grip[stepping] = commanded[stepping, i]
            te = time.perf_counter()
            succ, truncated = envs.step(actions[:, i], active)
            clocks.env += time.perf_counter() - te
            clocks.env_steps += len(stepping)
            self.t += 1
            self.clock[stepping] += 1
            self.ee[stepping] = envs.read(tcp_pose, stepping.tolist()).to(DTYPE)
            for b, objects in _objects(self.spec, envs, self.names, self.recs, stepping.tolist()).items():
                rec = self.recs[b]
                rec.grips.append(self.grip[b].clone())
                rec.skills.append(self.skill[b].clone())
                rec.pose(self.ee[b].clone(), objects)
            succ = succ & active  # an ended env is not stepped; its record stays frozen
            self.first[succ & ~self.success] = self.t  # lockstep: every stepping env has taken t steps
            self.at_end[active] = succ[active]
            self.success |= succ
            ended = truncated | (self.success if config.stop_on_success else torch.zeros_like(self.success))
            ended &= active
            self.wall[ended] = time.perf_counter() - self.t0
            active &= ~ended
            if not bool(active.any()):
                break
        return n_exec

    def switch_skills(self, chunk: Chunk, rows: torch.Tensor, n_exec: int) -> None:
        """A running env's skill ends when the composed progress at its last executed
        element passes ``switch_threshold``, or when its timeout fires; the next skill
        holds the EE and object frames read now."""
        config, skill, clock = self.config, self.skill, self.clock
        live = self.active[rows]
        p = chunk.progress[:, n_exec - 1]
        done = (p >= config.switch_threshold) & live
        k = skill[rows]
        if config.skill_timeouts is not None:
            budget = torch.as_tensor([config.skill_timeouts[int(x)] for x in k])
            fired = (clock[rows] >= budget) & ~done & (k < self.last) & live  # the last skill ends with the episode
            for b in rows[fired].tolist():
                self.recs[b].timeouts.append(int(skill[b]))
            done |= fired
        advance = rows[done & (k < self.last)]
        if len(advance):
            skill[advance] += 1
            clock[advance] = 0
            self.held[EE_FRAME][advance] = self.ee[advance]
            for name, pose in self.source.read(self.envs, self.names, advance.tolist()).items():
                self.held[name][advance] = pose

    def episodes(self) -> list[Episode]:
        """One Episode per seed, in order (the envs still running end at the step budget)."""
        self.wall[self.active] = time.perf_counter() - self.t0
        measured_end = not self.config.stop_on_success
        return [self.recs[b].episode(s, bool(self.success[b]), float(self.wall[b]),
                                     bool(self.at_end[b]) if measured_end else None, int(self.first[b]) or None)
                for b, s in enumerate(self.seeds)]


def _objects(spec: TaskSpec, envs, names: list[str], recs: list[_Record], rows: list[int]) -> dict:
    """Row -> (frame name -> (7,) world pose, through the spec's readers) for each of
    ``rows``; None for the rows that do not record objects."""
    out: dict = {b: None for b in rows}
    wanted = [b for b in rows if recs[b].objects is not None]
    if wanted:
        poses = {n: envs.read(spec.frame_readers[n], wanted).to(DTYPE) for n in names}
        out.update({b: {n: p[j] for n, p in poses.items()} for j, b in enumerate(wanted)})
    return out


def run_episode(spec: TaskSpec, env, policy: Policy, seed: int, config: RolloutConfig | None = None,
                frame_source: FrameSource | None = None) -> Episode:
    """One episode: :func:`run_episodes` with a batch of one env."""
    return run_episodes(spec, env, policy, [seed], config, frame_source)[0]
