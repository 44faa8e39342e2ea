"""The policy interface the rollout loop drives (docs/design.md, "Interfaces")."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Protocol

import torch

HORIZON = 16  # T_p: elements of each predicted chunk (docs/design.md)
EXEC_HORIZON = 8  # T_a: elements of each chunk the rollout executes before the next call (docs/design.md)


@dataclasses.dataclass
class Diagnostics:
    """What one policy call shows of how it made its chunk, for traces and the viewer.

    Batch first: B envs, F streams of the call's skill, K particles, T = T_p; world frame,
    poses ``[x, y, z, qw, qx, qy, qz]`` (wxyz, metres); weights over the velocity dims
    ``[x, y, z, rx, ry, rz, gripper]``. Rows of envs a call did not compose (a skill with
    one stream, beside composed ones) are NaN.

    Attributes:
        stream_samples: (B, F, T, 7) each stream's own world sample (a single-stream
            policy: F = 1, its chunk).
        weights: (B, F, 7) at the last executed element (index T_a - 1) of the lead
            particle, or None (no composition).
        weights_chunk: (B, F, T, 7) the lead particle's weights at every element, or None.
        particles: (B, F, K, T, 7) each stream's particles when K > 1, else None.
        composed_particles: (B, K, T, 7) every particle's composed chunk when K > 1, else None.
        nfe: network evaluations per stream in the call, or None.
    """

    stream_samples: torch.Tensor
    weights: torch.Tensor | None = None
    weights_chunk: torch.Tensor | None = None
    particles: torch.Tensor | None = None
    composed_particles: torch.Tensor | None = None
    nfe: int | None = None

    def tensors(self) -> dict[str, torch.Tensor]:
        """The batch-first tensors that are set, by field name."""
        return {f.name: v for f in dataclasses.fields(self) if isinstance(v := getattr(self, f.name), torch.Tensor)}

    def rows(self, idx) -> Diagnostics:
        """The rows ``idx`` (a slice or an index tensor) of every tensor."""
        return dataclasses.replace(self, **{k: v[idx] for k, v in self.tensors().items()})

    def scatter(self, rows: torch.Tensor, B: int, into: Diagnostics | None = None) -> Diagnostics:
        """These diagnostics of rows ``rows`` (b,) of a B-row call, placed into ``into`` (the
        call's other skills so far) or into NaN; a field whose shape differs from ``into``'s
        (a skill with other F or K) starts again from NaN."""
        out = {}
        for k, v in self.tensors().items():
            full = None if into is None else getattr(into, k)
            if full is None or full.shape[1:] != v.shape[1:]:
                full = v.new_full((B, *v.shape[1:]), float("nan"))
            full[rows] = v
            out[k] = full
        return dataclasses.replace(self, **out)


@dataclasses.dataclass
class Chunk:
    """A predicted action chunk for B envs. World frame, wxyz, metres.

    Attributes:
        poses: (B, T_p, 7) EE target poses.
        gripper: (B, T_p) gripper commands, 1 open, -1 closed.
        progress: (B, T_p) composed skill progress of each element.
        diagnostics: how the chunk was made (:class:`Diagnostics`), or None.
    """

    poses: torch.Tensor
    gripper: torch.Tensor
    progress: torch.Tensor
    diagnostics: Diagnostics | None = None

    def __post_init__(self) -> None:
        if self.poses.ndim != 3 or self.poses.shape[-1] != 7:
            raise ValueError(f"Chunk.poses must be (B, T_p, 7), got {tuple(self.poses.shape)}")
        if self.gripper.shape != self.poses.shape[:2] or self.progress.shape != self.poses.shape[:2]:
            raise ValueError(
                f"Chunk.gripper and Chunk.progress must be (B, T_p) = {tuple(self.poses.shape[:2])}, "
                f"got {tuple(self.gripper.shape)} and {tuple(self.progress.shape)}"
            )


class Policy(Protocol):
    """What the rollout loop calls.

    ``reset(seeds)`` starts one episode per seed (the env reset seeds, in batch order);
    every random draw of episode b then comes from its own generator, seeded from (the
    policy's seed, seeds[b]), so an episode's result does not depend on its batch.
    ``reset()`` without seeds keeps one generator for the whole batch.
    """

    def reset(self, seeds: Sequence[int] | None = None) -> None: ...

    def predict(self, ee_pose: torch.Tensor, held: dict[str, torch.Tensor], gripper: torch.Tensor,
                *, skill: torch.Tensor, episodes: torch.Tensor | None = None) -> Chunk:
        """ee_pose: (b, 7) world; held: frame name -> (b, 7) world, the skills' frame poses
        as the rollout holds them; gripper: (b,) last commanded gripper; skill: (b,) skill
        index per row; episodes: (b,) which episodes of the last reset these rows are
        (default: all, in order; the rollout passes the episodes still running). Returns a
        Chunk of T_p >= T_a."""
        ...


def index_rows(index) -> torch.Tensor:
    """A policy's row bookkeeping (skill per row, episode per row), from a sequence or an
    index tensor on any device, as a CPU long tensor: it picks generators (a Python list),
    is compared and indexed on the CPU, and a CPU index reads and writes tensors on any device."""
    return torch.as_tensor(index, dtype=torch.long, device="cpu")  # cpu: row bookkeeping (see the docstring)


def episode_rows(episodes: torch.Tensor | None, b: int) -> torch.Tensor:
    """(b,) episode index of each input row, on the CPU (:func:`index_rows`): ``episodes``,
    or 0..b-1 when every episode is there."""
    if episodes is None:
        return torch.arange(b)  # cpu: row bookkeeping (index_rows)
    episodes = index_rows(episodes).reshape(-1)
    if len(episodes) != b:
        raise ValueError(f"episodes names {len(episodes)} episodes for {b} input rows")
    return episodes
