"""Log-variance supervision: a discrete-time Gaussian process over skill progress (MiDiGaP-style).

For one stream, the local poses of all demos of a skill are binned by progress. In
each bin the mean pose is the tangent (Karcher) mean, and the variance is the
per-dimension variance of the tangent vectors at that mean. The per-bin log variances
are smoothed across bins and looked up by progress to supervise the logvar head.
"""

from __future__ import annotations

import dataclasses

import torch

import msgbench.geometry as g

MIN_VAR = 1e-6  # floor (world units^2): a bin where every demo agrees is not infinitely certain


@dataclasses.dataclass
class VarianceTable:
    """logvar: (n_bins, 6) world-unit log variances of [x, y, z, rx, ry, rz] in the stream's frame,
    at bin centres (k + 0.5) / n_bins of progress."""

    logvar: torch.Tensor

    @property
    def n_bins(self) -> int:
        return self.logvar.shape[0]

    def lookup(self, progress: torch.Tensor) -> torch.Tensor:
        """(..., ) progress in [0, 1] -> (..., 6) log variances, linear between bin centres."""
        x = (progress.clamp(0, 1) * self.n_bins - 0.5).clamp(0, self.n_bins - 1)
        lo = x.floor().long().clamp(max=self.n_bins - 1)
        hi = (lo + 1).clamp(max=self.n_bins - 1)
        w = (x - lo.to(x.dtype))[..., None]
        table = self.logvar.to(progress.dtype)
        return (1 - w) * table[lo] + w * table[hi]


def grouped(logvar: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 2): position and rotation log variances as the log of the mean variance."""
    var = logvar.exp()
    return torch.stack([var[..., :3].mean(-1), var[..., 3:6].mean(-1)], dim=-1).log()


def _smooth(values: torch.Tensor, width: float) -> torch.Tensor:
    """Gaussian smoothing across bins (dim 0), width in bins; edges renormalised."""
    if width <= 0:
        return values
    n = values.shape[0]
    idx = torch.arange(n, dtype=values.dtype)
    kernel = torch.exp(-0.5 * ((idx[:, None] - idx[None]) / width) ** 2)
    kernel = kernel / kernel.sum(1, keepdim=True)
    return kernel @ values


def variance_table(poses: torch.Tensor, progress: torch.Tensor, n_bins: int = 10,
                   smooth: float = 1.0) -> VarianceTable:
    """Per-progress-bin log variances of local poses.

    Args:
        poses: (M, 7) local EE poses (one per demo action), metres, wxyz.
        progress: (M,) progress of each, in (0, 1].
        n_bins: number of progress bins.
        smooth: Gaussian smoothing width in bins (0: none).

    Returns:
        VarianceTable. Empty bins take their nearest filled neighbour's value.
    """
    if poses.shape[0] != progress.shape[0]:
        raise ValueError(f"poses {tuple(poses.shape)} and progress {tuple(progress.shape)} disagree")
    poses = poses.to(torch.float64)
    bins = (progress.to(torch.float64) * n_bins).ceil().long().clamp(1, n_bins) - 1
    out = torch.full((n_bins, 6), float("nan"), dtype=torch.float64)
    for k in range(n_bins):
        sel = poses[bins == k]
        if len(sel) < 2:
            continue
        mean = g.weighted_pose_mean(sel, torch.ones(len(sel), dtype=torch.float64))
        tangent = g.pose_log(mean.expand_as(sel), sel)
        out[k] = tangent.var(dim=0, unbiased=True).clamp_min(MIN_VAR).log()
    filled = (~out.isnan().any(1)).nonzero().flatten()
    if len(filled) == 0:
        raise ValueError("every progress bin has fewer than 2 poses; use fewer bins or more demos")
    for k in range(n_bins):
        if out[k].isnan().any():
            out[k] = out[filled[(filled - k).abs().argmin()]]
    return VarianceTable(_smooth(out, smooth))
