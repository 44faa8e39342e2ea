"""Each stream's score from its velocity (docs/design.md, "Flow MCMC"), written once for both backends.

For a prior N(mu_f, s^2) and the linear path, ``E[x0 | z] = x0_hat = z - t v_f``, so

- Euclidean: ``score_f = -(x0_hat - mu_f) / ((1-t) s^2)``;
- rotation, in the body tangent at q_z: ``-Log(q_mu^-1 q_z Exp(-t omega_f)) / ((1-t) s_r^2)``
  (the mismatch between tangent spaces is ignored, exact for small angles).

Under a ``mixture`` prior (M components mu_k) E[mu | z] is not given by v. We take the
component means weighted by their responsibilities, an APPROXIMATION: ``r_k ∝ N(z; (1-t)
mu_k + t x1_hat, sigma_t^2)`` with x1_hat = z + (1-t) v the stream's own endpoint estimate
and sigma_t^2 = (1-t)^2 s^2 + t^2 c^2 (c the data scale, default s). Since ``z - (1-t) mu_k -
t x1_hat = (1-t) (x0_hat - mu_k)``, only x0_hat is needed; the score is the r-weighted sum of
the component scores (rotations: of the body-tangent offsets). It is exact at t = 0 and for
one component; where the components' time-t marginals overlap (t near 1), r_k is a guess:
the true one depends on the data, which v does not reveal. One component is drawn per
chunk, so the log densities add over T.

Shapes: Z (B, K, T, F', 8) world states, v (B, K, T, F, 7) world velocities, scores
(B, K, T, F, 7); the priors' world means (B, K', T, F, M, 8) (K' = 1, or K per-particle
means; M = 1 for Gaussian priors) and stds (F, 3) [pos m, rot rad, gripper].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from types import ModuleType

import torch

from msgbench.compose.priors import MixturePrior
from msgbench.geometry import quaternion


def group_to_dims(x: torch.Tensor) -> torch.Tensor:
    """(..., 3) per group [pos, rot, grip] -> (..., 7) per velocity dim."""
    return x[..., [0, 0, 0, 1, 1, 1, 2]]


def pad_components(components: list[torch.Tensor], dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """F tensors with M_f components along ``dim`` -> one tensor with M = max M_f there,
    stacked over F at -2, and a mask (F, M) of the real components (the padding repeats
    each stream's first component; its responsibility is set to 0), on the components' device."""
    M = max(c.shape[dim] for c in components)
    mask = torch.zeros(len(components), M, dtype=torch.bool, device=components[0].device)
    padded = []
    for f, c in enumerate(components):
        mask[f, :c.shape[dim]] = True
        first = c.narrow(dim, 0, 1)
        reps = [1] * c.ndim
        reps[dim] = M - c.shape[dim]
        padded.append(torch.cat([c, first.repeat(*reps)], dim=dim))
    return torch.stack(padded, dim=-2), mask


@dataclasses.dataclass
class PriorStats:
    """The F priors' world images (float64): means (B, K', T, F, M, 8), mask (F, M) of the real
    components, std (F, 3) [pos m, rot rad, gripper]; ``mixture``: any prior is a mixture."""

    means: torch.Tensor
    mask: torch.Tensor
    std: torch.Tensor
    mixture: bool

    @classmethod
    def of(cls, backend) -> PriorStats:
        """Through the backend's frame maps (``to_world``)."""
        streams = backend.streams
        std = torch.stack([s.prior.world_std(s.norm) for s in streams])
        if not any(isinstance(s.prior, MixturePrior) for s in streams):
            mean = torch.stack([s.prior.particle_means() for s in streams], dim=-2).to(torch.float64)
            mask = torch.ones(len(streams), 1, dtype=torch.bool, device=mean.device)
            return cls(backend.to_world(mean).unsqueeze(-2), mask, std, False)
        local, mask = pad_components([s.prior.components() for s in streams], dim=1)  # (B, M, T, F, 8)
        means = backend.to_world(local.to(torch.float64)).permute(0, 2, 3, 1, 4)[:, None]
        return cls(means, mask, std, True)


def _left_product(q: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda p: quaternion.quat_mul(q, p)


class PriorScores:
    """The F streams' scores at flow times t < 1, with what does not change within a call
    (the priors' world means, their inverse rotations, variances) prepared once.

    Args:
        stats: the priors' world images.
        data_scale: c (3,) per group for the responsibilities, or None (each prior's s).
        dtype: the dtype the scores are computed in.
        quat: the quaternion operations; ``fixed_left(q)`` gives ``p -> q * p`` for fixed q.
    """

    def __init__(self, stats: PriorStats, data_scale, dtype: torch.dtype, *, quat: ModuleType = quaternion,
                 fixed_left: Callable = _left_product):
        mu = stats.means.to(dtype)
        self.quat, self.mixture, self.std = quat, stats.mixture, stats.std
        self.mu_pos, self.mu_grip = mu[..., :3], mu[..., 7:]
        self.inverse_mean = fixed_left(quat.quat_conj(mu[..., 3:7]))  # q_mu^-1 * .
        var = group_to_dims(stats.std ** 2)  # (F, 7) float64
        self.var = var.to(dtype)
        if self.mixture:
            zeros = torch.zeros(stats.mask.shape, dtype=dtype, device=stats.mask.device)
            self.log_mask = zeros.masked_fill(~stats.mask, float("-inf"))
            self._var64 = var
            c = None if data_scale is None else torch.tensor(data_scale, dtype=torch.float64, device=var.device)
            self._c2 = var if c is None else group_to_dims(c ** 2)
            self._resp: dict[float, torch.Tensor] = {}

    @classmethod
    def of(cls, backend, data_scale=None) -> PriorScores:
        """For a backend's streams, in its loop dtype and with its quaternion operations."""
        return cls(PriorStats.of(backend), data_scale, backend.dtype, quat=backend.quat,
                   fixed_left=backend.fixed_left)

    def scale(self, t: float) -> torch.Tensor:
        """(F, 7) ``-1 / ((1 - t) s^2)``: the same for the M corrector steps at one flow time."""
        return -1.0 / ((1.0 - t) * self.var)

    def resp_scale(self, t: float) -> torch.Tensor:
        """(F, 1, 7) ``(1-t)^2 / sigma_t^2``: the responsibilities' precision on x0_hat - mu_k."""
        if t not in self._resp:
            prec = (1.0 - t) ** 2 / ((1.0 - t) ** 2 * self._var64 + t ** 2 * self._c2)
            self._resp[t] = prec[:, None].to(self.var.dtype)
        return self._resp[t]

    def __call__(self, Z: torch.Tensor, v: torch.Tensor, t: float, scale: torch.Tensor) -> torch.Tensor:
        """Scores (B, K, T, F, 7) at states Z (B, K, T, F', 8) with world velocities v; scale: :meth:`scale`."""
        tv = t * v
        x0_pos = (Z[..., :3] - tv[..., :3]).unsqueeze(-2) - self.mu_pos  # (B, K, T, F, M, 3)
        x0_grip = (Z[..., 7:] - tv[..., 6:]).unsqueeze(-2) - self.mu_grip
        x0_q = self.quat.quat_mul(Z[..., 3:7], self.quat.quat_exp(-tv[..., 3:6]))  # (B, K, T, F, 4)
        d_rot = self.quat.quat_log(self.inverse_mean(x0_q.unsqueeze(-2)))
        diff = torch.cat([x0_pos, d_rot, x0_grip], dim=-1)  # (B, K, T, F, M, 7)
        if not self.mixture:
            return diff.squeeze(-2) * scale
        # APPROXIMATION (module docstring): responsibilities under N(x1_hat, c^2) data, summed over T
        logits = -0.5 * (diff.square() * self.resp_scale(t)).sum(-1).sum(2, keepdim=True) + self.log_mask
        r = torch.softmax(logits, dim=-1).unsqueeze(-1)  # (B, K, 1, F, M, 1)
        return (r * diff).sum(-2) * scale


def mixture_scores(Z: torch.Tensor, v: torch.Tensor, t, mus: list[torch.Tensor], std: torch.Tensor,
                   data_scale: torch.Tensor | None = None) -> torch.Tensor:
    """Each stream's score under a Gaussian-mixture prior, world units, through
    ``msgbench.geometry``: an APPROXIMATION (module docstring).

    Z: (B, K, T, F', 8); v: (B, K, T, F, 7) world velocities; t < 1 (float or scalar tensor);
    mus: F tensors (B, 1, T, M_f, 8) of world component means; std: (F, 3) [pos, rot,
    gripper]; data_scale: (3,) c, or None for each stream's own prior std.
    Returns (B, K, T, F, 7).
    """
    means, mask = pad_components(list(mus), dim=-2)
    means = means.transpose(-3, -2)  # (B, 1, T, F, M, 8)
    c = None if data_scale is None else tuple(float(x) for x in data_scale)
    scores = PriorScores(PriorStats(means, mask, std.to(means.device, torch.float64), True), c, Z.dtype)
    t = float(t)
    return scores(Z, v, t, scores.scale(t))


__all__ = ["PriorScores", "PriorStats", "group_to_dims", "mixture_scores", "pad_components"]
