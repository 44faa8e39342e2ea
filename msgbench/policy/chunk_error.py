"""How far one stream's sampled chunks land from the demos' commanded chunks.

The measure behind the learning curve and the per-stream diagnostics: for every step of
the given demos, one chunk sampled from the stream at that step's observation, against
the chunk the demo commanded, in the stream's own frame.
"""

from __future__ import annotations

import dataclasses

import torch

import msgbench.geometry as g
from msgbench.data.dataset import stream_samples
from msgbench.policy.stream import StreamModel

HELD_OUT_SEED = 7_000  # demos held out for the chunk error: inside the validation range, past its episodes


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
def chunk_errors(model: StreamModel, demos, skill: int, *, steps: int, seed: int = 0) -> ChunkErrors:
    """One sampled chunk per step of ``demos`` inside ``skill`` (``steps`` Euler steps)."""
    s = stream_samples(demos, skill, model.frame, model.cfg.horizon, model.cfg.frame_rule, model.cfg.context)
    dtype = next(model.parameters()).dtype
    z1, _ = model.sample(s.obs.to(dtype), s.gripper_now.to(dtype), steps=steps,
                         context=s.context.to(dtype) if model.cfg.context else None,
                         generator=torch.Generator().manual_seed(seed))
    local = model.to_local_poses(z1)[0].to(s.chunk.dtype)  # a float32 model against float64 demos
    pos = (local[..., :3] - s.chunk[..., :3]).norm(dim=-1).mean(dim=-1)
    rot = g.quat_angle(s.chunk[..., 3:], local[..., 3:]).mean(dim=-1)
    return ChunkErrors(pos=pos.double(), rot=rot.double(), progress=s.progress[:, 0].double())
