"""Model units <-> world units for one stream: a shift and ONE isotropic scale alpha.

A stream normalises positions as ``x_model = (x_local - shift) / alpha``. Rotations and
the gripper are never scaled: per-axis scaling would break rotation equivariance and
with it sample matching (docs/design.md, "Numbers and priors"). Every conversion goes
through :func:`to_world` / :func:`to_model`, so the rule lives in one place:

=========  ====================  =====================
quantity   model -> world        world -> model
=========  ====================  =====================
position   shift + alpha * x     (x - shift) / alpha
velocity   alpha * v             v / alpha
score      s / alpha             alpha * s
logvar     psi + 2 log alpha     psi - 2 log alpha
std        alpha * s             s / alpha
=========  ====================  =====================

Only the linear (position) part of a quantity is converted; pass ``linear=`` to say
which trailing slice that is (the first 3 entries by default).
"""

from __future__ import annotations

import dataclasses
import math

import torch

KINDS = ("position", "velocity", "score", "logvar", "std")


@dataclasses.dataclass(frozen=True)
class Normalizer:
    """shift: (3,) metres, in the stream's frame; alpha: metres per model unit (> 0)."""

    shift: tuple[float, float, float]
    alpha: float

    def __post_init__(self) -> None:
        if not (self.alpha > 0 and math.isfinite(self.alpha)):
            raise ValueError(f"alpha must be a positive finite scale, got {self.alpha}")

    @classmethod
    def fit(cls, positions: torch.Tensor, min_alpha: float = 1e-3) -> Normalizer:
        """Shift = mean; alpha = RMS distance to it (isotropic). positions: (..., 3) metres."""
        flat = positions.reshape(-1, 3).to(torch.float64)
        shift = flat.mean(0)
        alpha = float((flat - shift).square().sum(-1).mean().sqrt())
        return cls(tuple(float(v) for v in shift), max(alpha, min_alpha))

    def to_world(self, kind: str, value: torch.Tensor, linear: slice = slice(0, 3)) -> torch.Tensor:
        return convert(kind, value, self, to="world", linear=linear)

    def to_model(self, kind: str, value: torch.Tensor, linear: slice = slice(0, 3)) -> torch.Tensor:
        return convert(kind, value, self, to="model", linear=linear)


def convert(kind: str, value: torch.Tensor, norm: Normalizer, *, to: str,
            linear: slice = slice(0, 3)) -> torch.Tensor:
    """Convert ``value[..., linear]`` between model and world units; the rest passes through.

    Args:
        kind: one of position, velocity, score, logvar, std.
        value: (..., D) tensor; for logvar 2D grouped values use ``linear=slice(0, 1)``.
        norm: the stream's normalizer.
        to: "world" or "model".
    """
    if kind not in KINDS:
        raise ValueError(f"unknown unit kind {kind!r}; allowed: {', '.join(KINDS)}")
    if to not in ("world", "model"):
        raise ValueError(f"to must be 'world' or 'model', got {to!r}")
    a = norm.alpha
    lin = value[..., linear]
    fwd = to == "world"
    if kind == "position":
        shift = torch.as_tensor(norm.shift, dtype=value.dtype, device=value.device)
        new = shift + a * lin if fwd else (lin - shift) / a
    elif kind in ("velocity", "std"):
        new = lin * a if fwd else lin / a
    elif kind == "score":
        new = lin / a if fwd else lin * a
    else:  # logvar
        new = lin + 2 * math.log(a) if fwd else lin - 2 * math.log(a)
    out = value.clone()
    out[..., linear] = new
    return out
