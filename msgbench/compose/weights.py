"""Weightings of F >= 2 streams (docs/design.md, "Weightings" and "What composition samples").

Every weighting returns weights of shape ``(..., F, 7)``: one weight per stream and per
velocity dimension ``[x, y, z, rx, ry, rz, gripper]``. The gripper is weighted with the
position group. The leading dims broadcast against the composer's ``(B, K, T)``.
Stream 0 is the source stream (the skill's first frame), the others are targets.

- Schedules on the composed progress p (the unweighted mean over streams), f(p):
  constant 1/2, threshold 1[p < 0.5], linear 1 - p, exponential (1 - p)^4,
  linear_as_printed p. Source weight f(p); the F - 1 targets share 1 - f(p) equally.
- logvar 6D / 2D: ``w ∝ exp(-psi_world)`` per dimension (6D) or per group (2D:
  position, rotation), normalised over streams. ``normalise=False`` keeps the plain
  precisions ``exp(-psi)`` (the plain score sum: the true product of Gaussians).
- particle 6D / 2D: ``w ∝ 1 / var`` over K particles per stream, per dimension or per
  group; rotations use the tangent at each stream's particle mean.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch

from msgbench.compose import kernels
from msgbench.geometry.mean import karcher_mean

SCHEDULES: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "constant": lambda p: torch.full_like(p, 0.5),
    "threshold": lambda p: (p < 0.5).to(p.dtype),
    "linear": lambda p: 1.0 - p,
    "exponential": lambda p: (1.0 - p) ** 4,
    "linear_as_printed": lambda p: p,
}
WEIGHTINGS = (*SCHEDULES, "logvar_6d", "logvar_2d", "particle_6d", "particle_2d")
VAR_EPS = 1e-12


def _unknown(kind: str, name: str, allowed) -> ValueError:
    return ValueError(f"unknown {kind} {name!r}; allowed: {', '.join(allowed)}")


def to_velocity_dims(w: torch.Tensor) -> torch.Tensor:
    """(..., F, G) with G in {1, 2, 6, 7} -> (..., F, 7) over [x, y, z, rx, ry, rz, gripper].

    G=2 is [position, rotation] (gripper follows position); G=6 gets the gripper from the
    mean position weight; G=1 is one scalar per stream. A 1-D tensor (F,) is read as
    scalar weights per stream.
    """
    w = torch.as_tensor(w)  # cpu: Python weights have no device to follow; a tensor keeps its own
    if w.ndim == 1:
        w = w[:, None]
    G = w.shape[-1]
    if G == 1:
        return w.expand(*w.shape[:-1], 7)
    if G == 2:
        p, r = w[..., :1], w[..., 1:]
        return torch.cat([p, p, p, r, r, r, p], dim=-1)
    if G == 6:
        return torch.cat([w, w[..., :3].mean(-1, keepdim=True)], dim=-1)
    if G == 7:
        return w
    raise ValueError(f"weights must be (F,) or (..., F, G) with G in 1, 2, 6, 7; got {tuple(w.shape)}")


def normalise_over_streams(w: torch.Tensor) -> torch.Tensor:
    """(..., F, D) non-negative -> weights summing to 1 over F per dimension."""
    return w / w.sum(dim=-2, keepdim=True).clamp_min(VAR_EPS)


def schedule(name: str, progress: torch.Tensor, n_streams: int) -> torch.Tensor:
    """Schedule weights from the composed progress.

    Args:
        name: one of :data:`SCHEDULES`.
        progress: (...,) composed progress p in [0, 1].
        n_streams: F >= 2.

    Returns:
        (..., F, 1): source f(p), each target (1 - f(p)) / (F - 1).
    """
    if name not in SCHEDULES:
        raise _unknown("schedule", name, SCHEDULES)
    if n_streams < 2:
        raise ValueError(f"a schedule weights F >= 2 streams, got F={n_streams}")
    f = SCHEDULES[name](progress.clamp(0.0, 1.0))
    rest = ((1.0 - f) / (n_streams - 1)).unsqueeze(-1).expand(*f.shape, n_streams - 1)
    return torch.cat([f.unsqueeze(-1), rest], dim=-1).unsqueeze(-1)


def logvar_weights(logvar_world: torch.Tensor, *, normalise: bool = True) -> torch.Tensor:
    """``w ∝ exp(-psi)`` per dimension.

    Args:
        logvar_world: (..., F, L) world-unit log variances, L = 6 (per dim) or 2 (grouped
            position, rotation), already mapped to world (see ``FrameStream``).
        normalise: normalise over streams per dimension (default); False keeps the plain
            precisions (the true product of the Gaussians).

    Returns:
        (..., F, L).
    """
    if logvar_world.shape[-1] not in (2, 6):
        raise ValueError(f"logvar must be (..., F, 6) or (..., F, 2), got {tuple(logvar_world.shape)}")
    if normalise:  # softmax over streams: stable for large |psi|
        return torch.softmax(-logvar_world, dim=-2)
    return torch.exp(-logvar_world)


def particle_variance(endpoints: torch.Tensor, dims: int, particle_dim: int = 1) -> torch.Tensor:
    """Variance across particles of each stream's endpoint estimate.

    Args:
        endpoints: (B, K, T, F, 8) world-frame states [pos, quat wxyz, gripper].
        dims: 6 (per dimension) or 2 (position = mean of the 3 position variances,
            rotation = mean of the 3 rotation-tangent variances).
        particle_dim: the K axis.

    Returns:
        (B, 1, T, F, dims); rotations in the tangent at each stream's Karcher mean.
    """
    if dims not in (2, 6):
        raise ValueError(f"particle variance dims must be 6 or 2, got {dims}")
    pos = endpoints[..., :3]
    q = endpoints[..., 3:7]
    # Karcher mean over K of each stream's rotations (uniform weights); called at every
    # flow step under particle weightings, hence the kernels.
    moved = q.movedim(particle_dim, -2)  # (B, T, F, K, 4)
    uniform = moved.new_full((*moved.shape[:-1], 3), 1.0 / moved.shape[-2])
    mean_q = karcher_mean(moved, uniform, quat=kernels).unsqueeze(particle_dim)  # (B, 1, T, F, 4)
    rot = kernels.quat_log(kernels.quat_mul(kernels.quat_conj(mean_q), q))
    var_p = pos.var(dim=particle_dim, unbiased=False, keepdim=True)
    var_r = rot.var(dim=particle_dim, unbiased=False, keepdim=True)
    if dims == 2:
        return torch.cat([var_p.mean(-1, keepdim=True), var_r.mean(-1, keepdim=True)], dim=-1)
    return torch.cat([var_p, var_r], dim=-1)


def particle_weights(endpoints: torch.Tensor, dims: int, *, normalise: bool = True,
                     eps: float = VAR_EPS) -> torch.Tensor:
    """``w ∝ 1 / var`` over K particles. endpoints (B, K, T, F, 8), K >= 2 -> (B, 1, T, F, dims)."""
    if endpoints.shape[1] < 2:
        raise ValueError(f"particle weights need K >= 2 particles, got K={endpoints.shape[1]}")
    prec = 1.0 / (particle_variance(endpoints, dims) + eps)
    return normalise_over_streams(prec) if normalise else prec


@dataclasses.dataclass
class WeightInputs:
    """What a weighting may read at one evaluation. F streams, world units.

    progress: (B, K, T, F) each stream's progress head. logvar: (B, K, T, F, L) world
    log variances. endpoints: (B, K, T, F, 8) each stream's endpoint estimate (final
    samples for the ensemble, ``z_t + (1 - t) v_f`` for flow and MCMC).
    """

    progress: torch.Tensor | None = None
    logvar: torch.Tensor | None = None
    endpoints: torch.Tensor | None = None

    @property
    def device(self) -> torch.device | None:
        """The inputs' device (fixed weights are put there), or None when none is given."""
        given = [x for x in (self.progress, self.logvar, self.endpoints) if x is not None]
        return given[0].device if given else None


@dataclasses.dataclass(frozen=True)
class Weighting:
    """A named weighting, or fixed weights.

    Attributes:
        name: one of :data:`WEIGHTINGS`, or "fixed" with ``fixed`` set.
        normalise: see :func:`logvar_weights`; schedules always sum to 1.
        fixed: weights (F,) or (..., F, G), used as given (normalised if ``normalise``).
    """

    name: str = "exponential"
    normalise: bool = True
    fixed: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.name == "fixed":
            if self.fixed is None:
                raise ValueError("the 'fixed' weighting needs weights")
        elif self.name not in WEIGHTINGS:
            raise _unknown("weighting", self.name, (*WEIGHTINGS, "fixed"))

    @property
    def needs(self) -> str | None:
        """Which WeightInputs field it reads: progress, logvar, endpoints, or None."""
        if self.name in SCHEDULES:
            return "progress"
        if self.name.startswith("logvar"):
            return "logvar"
        if self.name.startswith("particle"):
            return "endpoints"
        return None

    def raw(self, inputs: WeightInputs, n_streams: int) -> torch.Tensor:
        """Weights (..., F, 7), normalised over streams unless ``normalise=False``."""
        if self.name == "fixed":
            w = to_velocity_dims(torch.as_tensor(self.fixed, device=inputs.device))
            if w.shape[-2] != n_streams:
                raise ValueError(f"fixed weights are for {w.shape[-2]} streams, got F={n_streams}")
            return normalise_over_streams(w) if self.normalise else w
        need = self.needs
        if getattr(inputs, need) is None:
            raise ValueError(f"weighting {self.name!r} needs {need}, which the streams did not give")
        if need == "progress":
            return to_velocity_dims(schedule(self.name, inputs.progress.mean(-1), n_streams))
        if need == "logvar":
            L = 6 if self.name.endswith("6d") else 2
            lv = inputs.logvar
            if L == 2 and lv.shape[-1] == 6:
                # group 6D heads in world: the mean position variance (the trace) is frame-invariant
                from msgbench.policy.variance import grouped

                lv = grouped(lv)
            if lv.shape[-1] != L:
                raise ValueError(f"weighting {self.name!r} needs {L}-dim logvar heads, got {lv.shape[-1]}")
            return to_velocity_dims(logvar_weights(lv, normalise=self.normalise))
        dims = 6 if self.name.endswith("6d") else 2
        return to_velocity_dims(particle_weights(inputs.endpoints, dims, normalise=self.normalise))

    def __call__(self, inputs: WeightInputs, n_streams: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (score weights, velocity weights), both (..., F, 7).

        Score weights honour ``normalise``; velocity weights (for the flow and the mean
        of the ensemble) are always normalised over streams, so a velocity stays a
        convex combination.
        """
        w = self.raw(inputs, n_streams)
        return w, (w if self.normalise else normalise_over_streams(w))


def make_weighting(spec: str | Weighting | torch.Tensor, *, normalise: bool = True) -> Weighting:
    """A Weighting from a name, a Weighting, or fixed weights (F,) / (..., F, G)."""
    if isinstance(spec, Weighting):
        return spec
    if isinstance(spec, str):
        return Weighting(spec, normalise=normalise)
    return Weighting("fixed", normalise=normalise, fixed=torch.as_tensor(spec))  # cpu: config; moved where used
