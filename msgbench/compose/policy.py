"""MSGPolicy: trained streams + a composer + a weighting, behind the rollout's ``predict``.

Swapping the composer or the weighting needs no retraining: they are arguments here,
and the streams are the same objects. It imports no simulator.
"""

from __future__ import annotations

import dataclasses

import torch

import msgbench.geometry as g
from msgbench.compose import kernels
from msgbench.compose.composers import ComposeConfig, ComposeResult, compose
from msgbench.compose.streams import from_stream_model
from msgbench.compose.weights import make_weighting
from msgbench.frames import resolve_frame
from msgbench.policy import rng
from msgbench.policy.api import EXEC_HORIZON, Chunk, Diagnostics, episode_rows, index_rows
from msgbench.policy.single import SingleStreamPolicy, binary_gripper, stream_inputs
from msgbench.policy.stream import StreamModel


def check_skill_streams(skill: int, streams: list[StreamModel]) -> None:
    """Streams composed together must belong to one skill and share one prior (kind and scales):
    sample matching maps one world z0 into every frame, which only the same prior makes exact.
    Under ``mixture`` each stream keeps its own demo frame poses (its components)."""
    if not streams:
        raise ValueError(f"skill {skill} has no streams")
    for s in streams:
        if s.skill != skill:
            raise ValueError(f"stream {s.name} belongs to skill {s.skill}, not to skill {skill}")
    priors = {dataclasses.astuple(s.cfg.prior) for s in streams}
    if len(priors) > 1:
        raise ValueError(f"skill {skill}: streams were trained with different priors or prior scales "
                         f"{sorted(priors)}; retrain them with one prior")
    horizons = {s.cfg.horizon for s in streams}
    if len(horizons) > 1:
        raise ValueError(f"skill {skill}: streams predict different horizons {sorted(horizons)}")


def _stream_inputs(model: StreamModel, ee_pose: torch.Tensor, held: dict[str, torch.Tensor]):
    """``policy.single.stream_inputs`` with the EE pose mapped by ``kernels`` (no validation:
    the rollout's poses are unit), at every call: (B, 7) frame, (B, 7) EE in it, context."""
    if model.cfg.context:
        return stream_inputs(model, ee_pose, held)
    frame = g.check_pose(resolve_frame(model.frame, held).to(ee_pose.dtype), "frame")
    return frame, kernels.to_local(ee_pose, frame), None


class MSGPolicy:
    """Multi-stream policy.

    Args:
        skills: per skill, its streams in the skill's frame order (source first).
        config: how to compose (composer, weighting, steps, particles, ...): one
            ComposeConfig, as a suite's method builds it (``Method.compose_config``).
        exec_horizon: T_a; each particle's virtual pose for the next call is its own
            composed chunk's element at index T_a.
        seed: seeds every draw at each reset, so episodes are reproducible; with
            ``reset(seeds)`` each episode draws from its own generator (``policy.rng``), so
            its result does not depend on its batch.
        start_poses: (N, 7) world EE start poses of the training demos, from which the
            particle population's virtual poses are drawn at each reset (K > 1).
        impl: the composer backend, "fused" or "reference" (``composers.IMPLS``); the
            same maths, for measuring one against the other.

    A skill with one stream passes it straight through. The executed chunk is the lead
    particle's (particle 0), conditioned on the true EE pose; with K > 1 the others are
    conditioned on their virtual poses, kept across calls and skill transitions and
    re-drawn only at reset (a new episode).

    Every tensor of a call is on ee_pose's device (the streams must be there too); the
    rows' bookkeeping (skills, episodes, which episodes have virtual poses) stays on the
    CPU (``policy.api.index_rows``), and the draws are the CPU generators', moved.
    """

    def __init__(self, skills: list[list[StreamModel]], config: ComposeConfig | None = None, *,
                 exec_horizon: int = EXEC_HORIZON, seed: int = 0, start_poses: torch.Tensor | None = None,
                 impl: str = "fused"):
        for k, streams in enumerate(skills):
            check_skill_streams(k, streams)
        self.skills = skills
        self.cfg = config or ComposeConfig()
        self.weighting = make_weighting(self.cfg.weighting, normalise=self.cfg.normalise_weights)
        self.seed, self.impl = seed, impl
        self.start_poses, self.exec_horizon = start_poses, exec_horizon
        self.virtual: torch.Tensor | None = None  # (N, K, 7) world virtual EE poses per episode
        self.virtual_ready: torch.Tensor | None = None  # (N,) drawn yet this episode
        self.episodes: int | None = None  # N, from reset(seeds); None: the first call's batch
        self.generator: rng.Generator = None
        self._single = [SingleStreamPolicy([s[0]], steps=self.cfg.steps) if len(s) == 1 else None for s in skills]
        self.reset()

    def with_composition(self, **changes) -> MSGPolicy:
        """The same trained streams under another composition (``ComposeConfig`` fields
        replaced): no retraining."""
        return MSGPolicy(self.skills, dataclasses.replace(self.cfg, **changes), exec_horizon=self.exec_horizon,
                         seed=self.seed, start_poses=self.start_poses, impl=self.impl)

    def reset(self, seeds=None) -> None:
        self.generator = rng.for_episodes(self.seed, seeds)
        self.episodes = None if seeds is None else len(seeds)
        self.virtual = self.virtual_ready = None
        for single in self._single:
            if single is not None:
                single.generator = self.generator

    @torch.no_grad()
    def predict(self, ee_pose, held, gripper, *, skill, episodes=None) -> Chunk:
        B, T = ee_pose.shape[0], self.skills[0][0].cfg.horizon
        episodes, skill = episode_rows(episodes, B), index_rows(skill)
        poses = ee_pose.new_zeros(B, T, 7)
        grip, prog = ee_pose.new_zeros(B, T), ee_pose.new_zeros(B, T)
        diag: Diagnostics | None = None
        for k in torch.unique(skill).tolist():
            k = min(k, len(self.skills) - 1)
            rows = (skill.clamp(max=len(self.skills) - 1) == k).nonzero().flatten()
            held_k = {n: p[rows] for n, p in held.items()}
            if self._single[k] is not None:  # one stream: straight through
                chunk = self._single[k].predict(ee_pose[rows], held_k, gripper[rows], skill=skill[rows] * 0,
                                                episodes=episodes[rows])
                poses[rows], grip[rows], prog[rows] = chunk.poses, chunk.gripper, chunk.progress
                continue
            virtual = self._virtual_poses(ee_pose[rows], episodes[rows]) if self.cfg.particles > 1 else None
            streams = []
            for model in self.skills[k]:
                frame, ee_local, context = _stream_inputs(model, ee_pose[rows], held_k)
                cond = local_v = None
                if virtual is not None:  # per-particle conditions; the lead keeps the true pose
                    local_v = g.to_local(virtual, frame[:, None])
                    Kp = local_v.shape[1]
                    grip_k = gripper[rows][:, None].expand(-1, Kp).reshape(-1)
                    ctx_k = None if context is None else context[:, None].expand(-1, Kp, -1, -1).flatten(0, 1)
                    cond = model.condition(local_v.flatten(0, 1), grip_k, ctx_k).reshape(len(rows), Kp, -1)
                streams.append(from_stream_model(model, frame, ee_local, gripper[rows], context=context, cond=cond,
                                                 particle_poses=local_v))
            out = compose(streams, self.weighting, self.cfg, generator=rng.rows(self.generator, episodes[rows]),
                          impl=self.impl)
            if virtual is not None:
                idx = min(self.exec_horizon, out.state.shape[2] - 1)
                self.virtual[episodes[rows]] = out.state[:, :, idx, :7]
            lead = out.state[:, 0]  # (b, T, 8) world
            poses[rows] = torch.cat([lead[..., :3], lead[..., 3:7]], -1)
            grip[rows] = binary_gripper(lead[..., 7])
            prog[rows] = out.progress[:, 0] if out.progress is not None else 0.0
            new = self._diagnostics(out)
            diag = new if len(rows) == B else new.scatter(rows, B, diag)
        return Chunk(poses=poses, gripper=grip, progress=prog, diagnostics=diag)

    def _diagnostics(self, out: ComposeResult) -> Diagnostics:
        """One skill's composition in docs/design.md's layout (``policy.api.Diagnostics``): the lead
        particle's weights, at the last executed element and at every element, each
        stream's own world sample, and with K > 1 the particles."""
        idx = min(self.exec_horizon, out.stream_samples.shape[2]) - 1
        w = out.weights[:, 0].permute(0, 2, 1, 3)  # (b, F, T, 7)
        many = self.cfg.particles > 1
        return Diagnostics(stream_samples=out.stream_samples[:, 0, ..., :7].permute(0, 2, 1, 3),
                           weights=w[:, :, idx], weights_chunk=w,
                           particles=out.stream_samples[..., :7].permute(0, 3, 1, 2, 4) if many else None,
                           composed_particles=out.state[..., :7] if many else None, nfe=out.nfe)

    def _virtual_poses(self, ee_pose: torch.Tensor, episodes: torch.Tensor) -> torch.Tensor:
        """(b, K, 7) for the episodes ``episodes`` (b,): particle 0 is the true EE pose (b, 7); the
        others carry their virtual poses, drawn from the demos' start poses (each episode
        from its own generator) at the episode's first call."""
        K = self.cfg.particles
        N = self.episodes or int(episodes.max()) + 1
        if self.virtual is None or self.virtual.shape[0] < N:
            self.virtual = ee_pose.new_zeros(N, K, 7)
            self.virtual_ready = torch.zeros(N, dtype=torch.bool)  # cpu: bookkeeping, indexed by episodes
        new = ~self.virtual_ready[episodes]
        if bool(new.any()):
            fresh = episodes[new]
            if self.start_poses is not None:
                idx = rng.randint(len(self.start_poses), (len(fresh), K), generator=rng.rows(self.generator, fresh),
                                  device=ee_pose.device)
                self.virtual[fresh] = self.start_poses.to(ee_pose.device, ee_pose.dtype)[idx]
            else:
                self.virtual[fresh] = ee_pose[new][:, None].expand(-1, K, 7)
            self.virtual_ready[fresh] = True
        self.virtual[episodes, 0] = ee_pose
        return self.virtual[episodes]
