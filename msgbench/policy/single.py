"""A policy made of one stream per skill: the single-frame baselines behind the rollout interface."""

from __future__ import annotations

import torch

import msgbench.geometry as g
from msgbench.frames import resolve_frame
from msgbench.policy import rng
from msgbench.policy.api import Chunk, Diagnostics, episode_rows, index_rows
from msgbench.policy.flow import STEPS
from msgbench.policy.stream import StreamModel


def stream_inputs(model: StreamModel, ee_pose: torch.Tensor, held: dict[str, torch.Tensor]):
    """The frame pose (B, 7), EE pose in it (B, 7) and context poses in it (B, C, 7) for a stream."""
    frame = resolve_frame(model.frame, held).to(ee_pose.dtype)
    ctx = [g.to_local(resolve_frame(c, held).to(ee_pose.dtype), frame) for c in model.cfg.context]
    context = torch.stack(ctx, 1) if ctx else None
    return frame, g.to_local(ee_pose, frame), context


def binary_gripper(value: torch.Tensor) -> torch.Tensor:
    """Every demo commands the gripper fully open (1) or closed (-1); execute the flow's sign."""
    return torch.where(value >= 0, 1.0, -1.0).to(value.dtype)


class SingleStreamPolicy:
    """Samples the current skill's stream and maps its chunk to world.

    Args:
        streams: one trained stream per skill, in skill order.
        steps: Euler steps per sample.
        seed: seeds the prior noise at every reset, so episodes are reproducible; with
            ``reset(seeds)`` each episode draws from its own generator (``policy.rng``).
    """

    def __init__(self, streams: list[StreamModel], *, steps: int = STEPS, seed: int = 0):
        if not streams:
            raise ValueError("a SingleStreamPolicy needs one stream per skill")
        self.streams, self.steps, self.seed = streams, steps, seed
        self.generator: rng.Generator = None
        self.reset()

    def reset(self, seeds=None) -> None:
        self.generator = rng.for_episodes(self.seed, seeds)

    def predict(self, ee_pose, held, gripper, *, skill, episodes=None) -> Chunk:
        """``policy.api.Policy.predict``: the chunk on ee_pose's device (the streams' too), the
        rows' bookkeeping on the CPU (``policy.api.index_rows``)."""
        B, T = ee_pose.shape[0], self.streams[0].cfg.horizon
        episodes, skill = episode_rows(episodes, B), index_rows(skill)
        poses = ee_pose.new_zeros(B, T, 7)
        grip, prog = ee_pose.new_zeros(B, T), ee_pose.new_zeros(B, T)
        for k in torch.unique(skill).tolist():
            rows = (skill == k).nonzero().flatten()
            model = self.streams[min(k, len(self.streams) - 1)]
            held_k = {n: p[rows] for n, p in held.items()}
            frame, ee_local, context = stream_inputs(model, ee_pose[rows], held_k)
            z1, heads = model.sample(ee_local, gripper[rows], steps=self.steps, context=context,
                                     generator=rng.rows(self.generator, episodes[rows]))
            local, gr = model.to_local_poses(z1)
            poses[rows] = g.to_world(local, frame[:, None])
            grip[rows] = binary_gripper(gr)
            prog[rows] = heads.progress
        return Chunk(poses=poses, gripper=grip, progress=prog,
                     diagnostics=Diagnostics(stream_samples=poses[:, None].clone()))
