"""Log-variance supervision: a discrete-time Gaussian process over the demos (MiDiGaP-style).

For one stream, every demo's skill is time-aligned to the same N steps (N: the demos'
median skill length): each demo is resampled at progress (n + 1) / N, n = 0..N-1 (the progress labels'
convention: a skill of N actions is aligned as it is), by geodesic
interpolation between its two nearest actions. At each aligned step the mean pose is
the tangent (Karcher) mean across demos, and the variance the per-dimension variance
of the demos' tangent vectors at that mean. The per-step log variances are looked up by
progress to supervise the logvar head.

Pooling all the actions inside a coarse progress bin (the earlier targets) would count
the motion within the bin as variance and blur the sharp drops where demos converge
(the paper's Fig. 6b); one Gaussian per aligned step keeps them.
"""

from __future__ import annotations

import dataclasses

import torch

import msgbench.geometry as g

MIN_VAR = 1e-6  # floor (world units^2): a step where every demo agrees is not infinitely certain


@dataclasses.dataclass
class VarianceTable:
    """logvar: (N, 6) world-unit log variances of [x, y, z, rx, ry, rz] in the stream's frame,
    row n at progress (n + 1) / N (the aligned time steps)."""

    logvar: torch.Tensor

    @property
    def n_steps(self) -> int:
        return self.logvar.shape[0]

    def lookup(self, progress: torch.Tensor) -> torch.Tensor:
        """(..., ) progress in [0, 1] -> (..., 6) log variances, linear between rows."""
        x = (progress.clamp(0, 1) * self.n_steps - 1).clamp(0, self.n_steps - 1)
        lo = x.floor().long().clamp(max=self.n_steps - 1)
        hi = (lo + 1).clamp(max=self.n_steps - 1)
        w = (x - lo.to(x.dtype))[..., None]
        table = self.logvar.to(progress.device, progress.dtype)  # the table is plain data, not a module buffer
        return (1 - w) * table[lo] + w * table[hi]


def grouped(logvar: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 2): position and rotation log variances as the log of the mean variance."""
    var = logvar.exp()
    return torch.stack([var[..., :3].mean(-1), var[..., 3:6].mean(-1)], dim=-1).log()


def variance_table(poses: torch.Tensor, progress: torch.Tensor, demo: torch.Tensor,
                   n_steps: int | None = None) -> VarianceTable:
    """Per-aligned-time-step log variances of local poses across demos.

    Args:
        poses: (M, 7) local EE poses (one per demo action of the skill), metres, wxyz.
        progress: (M,) skill progress of each, in (0, 1].
        demo: (M,) the demo each pose comes from.
        n_steps: N, the aligned steps; default the median number of poses per demo.

    Returns:
        VarianceTable with N rows, row n at progress (n + 1) / N.

    Raises:
        ValueError: shapes disagree, or fewer than 2 demos (no variance across demos).
    """
    if not poses.shape[0] == progress.shape[0] == demo.shape[0]:
        raise ValueError(f"poses {tuple(poses.shape)}, progress {tuple(progress.shape)} and demo "
                         f"{tuple(demo.shape)} disagree")
    ids = demo.unique()
    if len(ids) < 2:
        raise ValueError(f"logvar targets need at least 2 demos of the skill, got {len(ids)}")
    poses, progress = poses.to(torch.float64), progress.to(torch.float64)
    rows = [demo == d for d in ids]
    n = int(n_steps or torch.stack([r.sum() for r in rows]).median())
    grid = (torch.arange(n, dtype=torch.float64, device=poses.device) + 1) / n
    aligned = torch.stack([_resample(poses[r], progress[r], grid) for r in rows], 1)  # (N, D, 7)
    mean = g.weighted_pose_mean(aligned, torch.ones(aligned.shape[:2], dtype=torch.float64, device=aligned.device))
    tangent = g.pose_log(mean.unsqueeze(1).expand_as(aligned), aligned)
    return VarianceTable(tangent.var(dim=1, unbiased=True).clamp_min(MIN_VAR).log())


def _resample(poses: torch.Tensor, progress: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """One demo's poses (S, 7) at progress ``grid`` (N,): geodesic interpolation between the
    two nearest actions, the first or last action outside their range."""
    order = progress.argsort()
    poses, progress = poses[order], progress[order]
    if len(poses) == 1:
        return poses.expand(len(grid), 7)
    hi = torch.searchsorted(progress.contiguous(), grid).clamp(1, len(poses) - 1)
    lo = hi - 1
    w = ((grid - progress[lo]) / (progress[hi] - progress[lo]).clamp_min(1e-12)).clamp(0, 1)
    return g.interpolate(poses[lo], poses[hi], w)
