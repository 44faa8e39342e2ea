"""How far one stream's sampled chunks land from the demos' commanded chunks.

The measure behind the learning curve and the per-stream diagnostics: for every step of
the given demos, one chunk sampled from the stream at that step's observation, against
the chunk the demo commanded, in the stream's own frame.
"""

from __future__ import annotations

import dataclasses

import torch

import msgbench.geometry as g
from msgbench.data.dataset import StreamSamples, stream_samples
from msgbench.policy.stream import StreamModel

ROT_LEVER = 0.1  # m per rad: a rotation error counts as the position error it makes 10 cm from the gripper


@dataclasses.dataclass(frozen=True)
class ChunkErrors:
    """Per demo step: mean position error (m) and rotation error (rad) over the chunk,
    and the skill progress at the step."""

    pos: torch.Tensor
    rot: torch.Tensor
    progress: torch.Tensor

    def __len__(self) -> int:
        return len(self.pos)


@torch.no_grad()
def sample_errors(model: StreamModel, s: StreamSamples, *, steps: int, seed: int = 0) -> ChunkErrors:
    """One sampled chunk per sample of ``s`` (``steps`` Euler steps) against its commanded chunk."""
    dtype = next(model.parameters()).dtype
    z1, _ = model.sample(s.obs.to(dtype), s.gripper_now.to(dtype), steps=steps,
                         context=s.context.to(dtype) if model.cfg.context else None,
                         generator=torch.Generator().manual_seed(seed))
    local = model.to_local_poses(z1)[0].to(s.chunk.dtype)  # a float32 model against float64 demos
    pos = (local[..., :3] - s.chunk[..., :3]).norm(dim=-1).mean(dim=-1)
    rot = g.quat_angle(s.chunk[..., 3:], local[..., 3:]).mean(dim=-1)
    return ChunkErrors(pos=pos.double(), rot=rot.double(), progress=s.progress[:, 0].double())


def chunk_errors(model: StreamModel, demos, skill: int, *, steps: int, seed: int = 0) -> ChunkErrors:
    """One sampled chunk per step of ``demos`` inside ``skill`` (``steps`` Euler steps)."""
    s = stream_samples(demos, skill, model.frame, model.cfg.horizon, model.cfg.frame_rule, model.cfg.context)
    return sample_errors(model, s, steps=steps, seed=seed)


def held_out_error(model: StreamModel, s: StreamSamples, *, steps: int = 10, seed: int = 0) -> float:
    """One number for early stopping: mean position error (m) plus ``ROT_LEVER`` (m per rad)
    times mean rotation error, over one sampled chunk per held-out sample. The seed is
    fixed, so two checkpoints are compared on the same noise."""
    e = sample_errors(model, s, steps=steps, seed=seed)
    return float(e.pos.mean()) + ROT_LEVER * float(e.rot.mean())
