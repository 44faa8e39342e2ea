"""Composers of F >= 2 world-frame streams (docs/design.md, "Composers", "Sample matching").

All composers work on real flow states, world frame, shape (B, K, T, 8) = [pos(3) m,
quat wxyz(4), gripper(1)], with K particles batched in every stream evaluation. Streams
are :class:`~msgbench.compose.streams.FrameStream`. Weights are (..., F, 7) over the
velocity dims [x, y, z, rx, ry, rz, gripper] (see ``weights``).

Internally the state is Z (B, K, T, F', 8): F' = 1 with sample matching (one shared
state), F' = F without (one state per stream, the paper's "w/o sample matching").
Stream f is evaluated at Z[..., min(f, F'-1), :].

- z0: with sample matching, one draw from stream 0's prior mapped to world (under a
  ``mixture`` prior: a component drawn, then its Gaussian) and read by every stream in its
  own frame; without, each stream's own draw.
- ``ensemble``: each stream integrates its own velocity from the matched z0 (or its own
  noise); the world samples are combined by the weighted per-dimension geodesic mean.
- ``flow``: every Euler step moves the state(s) with the composed world velocity
  ``sum_f w_f v_f(z_f)``; without matching the output is the weighted mean of the F
  final states.
- ``mcmc``: ``flow`` plus, at every flow time t < 1, M annealed Langevin corrector steps
  with the composed score ``sum_f w_f score_f``:
  Euclidean ``score_f = -(z - t v_f - mu_f) / ((1-t) s_f^2)``, rotation
  ``-Log(q_mu^-1 q_z Exp(-t omega_f)) / ((1-t) s_r^2)`` in the body tangent at q_z,
  step ``h = eta sigma_t^2``, ``sigma_t^2 = (1-t)^2 s^2 + t^2 c^2`` per group
  (s: prior std, stream mean of s^2; c: data scale, default s), and
  ``z <- z Exp(h score + sqrt(2h) eps)``. Under a ``mixture`` prior mu_f is not known
  from v: the score uses the responsibility-weighted component means, an APPROXIMATION
  (``scores``). Without matching (our extension, docs/design.md
  defines it only for ensemble and flow) each state gets the composed score at its own
  states and its own noise.
- ``mcmc_matched_steps``: ``flow`` with steps * (M + 1) Euler steps, the same number of
  network evaluations as ``mcmc``.

The control flow is written once (``solvers``) over a backend (``backend``): ``fused``
(batched frame maps, the loop in the fields' dtype; the default for FrameStreams of one
batch) or ``reference`` (each stream through ``msgbench.geometry``). The tests hold them equal.
"""

from __future__ import annotations

import dataclasses

from msgbench.compose.config import COMPOSERS, ComposeConfig, ComposeResult
from msgbench.compose.fused import FusedBackend, supports
from msgbench.compose.mean import weighted_state_mean
from msgbench.compose.reference import ReferenceBackend
from msgbench.compose.solvers import solve
from msgbench.compose.streams import FrameStream
from msgbench.compose.weights import make_weighting
from msgbench.policy import rng

IMPLS = ("fused", "reference")


def compose(streams, weighting=None, cfg: ComposeConfig | None = None, *,
            generator: rng.Generator = None, impl: str = "fused", **overrides) -> ComposeResult:
    """Compose F >= 2 streams into one world-frame sample.

    Args:
        streams: F >= 2 FrameStreams, stream 0 the source.
        weighting: a weighting name (``weights.WEIGHTINGS``), a ``Weighting``, or fixed
            weights (F,) / (..., F, G), G in {1, 2, 6, 7}; None: ``cfg.weighting``. A name
            or fixed weights are normalised as ``cfg.normalise_weights`` says.
        cfg: a ComposeConfig; keyword overrides replace its fields.
        generator: seeds every draw (prior noise, Langevin noise): a torch.Generator, or
            ``rng.EpisodeGenerators`` with one generator per env row (batch-independent draws).
        impl: the backend: "fused" (default; FrameStreams whose frames differ in batch size
            fall back to the reference) or "reference".

    Returns:
        ComposeResult; ``state`` is (B, K, T, 8) in world.
    """
    cfg = dataclasses.replace(cfg or ComposeConfig(), **overrides)
    weighting = make_weighting(cfg.weighting if weighting is None else weighting, normalise=cfg.normalise_weights)
    streams = list(streams)
    F = len(streams)
    if F < 2:
        raise ValueError(f"composition needs F >= 2 streams, got {F}; pass a single stream straight through")
    if impl not in IMPLS:
        raise ValueError(f"unknown compose impl {impl!r}; allowed: {', '.join(IMPLS)}")
    if not all(isinstance(s, FrameStream) for s in streams):
        raise TypeError("compose takes FrameStreams (msgbench.compose.streams), got "
                        + ", ".join(sorted({type(s).__name__ for s in streams})))
    backend = FusedBackend(streams) if impl == "fused" and supports(streams) else ReferenceBackend(streams)
    return solve(backend, weighting, cfg, generator)


__all__ = ["COMPOSERS", "IMPLS", "ComposeConfig", "ComposeResult", "compose", "weighted_state_mean"]
