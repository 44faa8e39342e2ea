"""Composers of F >= 2 world-frame streams (DESIGN.md, "Composers", "Sample matching").

All composers work on real flow states, world frame, shape (B, K, T, 8) = [pos(3) m,
quat wxyz(4), gripper(1)], with K particles batched in every stream evaluation. Streams
are :class:`~msgbench.compose.streams.FrameStream` (or anything with ``evaluate``,
``sample_prior_world`` and ``prior_world``). Weights are (..., F, 7) over the velocity
dims [x, y, z, rx, ry, rz, gripper] (see ``weights``).

Internally the state is Z (B, K, T, F', 8): F' = 1 with sample matching (one shared
state), F' = F without (one state per stream, the paper's "w/o sample matching").
Stream f is evaluated at Z[..., min(f, F'-1), :].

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
  ``z <- z Exp(h score + sqrt(2h) eps)``. Without matching (our extension, DESIGN.md
  defines it only for ensemble and flow) each state gets the composed score at its own
  states and its own noise.
- ``mcmc_matched_steps``: ``flow`` with steps * (M + 1) Euler steps, the same number of
  network evaluations as ``mcmc``.
"""

from __future__ import annotations

import dataclasses

import torch

import msgbench.geometry as g
from msgbench.compose.streams import StreamEval
from msgbench.compose.weights import Weighting, WeightInputs, make_weighting
from msgbench.policy.flow import euler_step, time_grid

COMPOSERS = ("ensemble", "flow", "mcmc", "mcmc_matched_steps")


@dataclasses.dataclass(frozen=True)
class ComposeConfig:
    """How to compose.

    Attributes:
        composer: one of :data:`COMPOSERS`.
        steps: Euler steps of the flow (N).
        particles: K samples per call, batched in every stream evaluation.
        sample_matching: one world z0 mapped into every frame (True), or independent
            prior noise per stream (False).
        mcmc_steps: M corrector steps per flow time (mcmc, mcmc_matched_steps).
        eta: corrector step-size factor, ``h = eta * sigma_t^2``.
        data_scale: c per group (pos m, rot rad, gripper) for sigma_t; None: the prior std.
        final_heads: evaluate every stream once more at t=1 for progress (and the
            weights of a final mean); costs F evaluations.
        keep_states: return the intermediate world states.
    """

    composer: str = "flow"
    steps: int = 10
    particles: int = 1
    sample_matching: bool = True
    mcmc_steps: int = 3
    eta: float = 0.01
    data_scale: tuple[float, float, float] | None = None
    final_heads: bool = True
    keep_states: bool = False

    def __post_init__(self) -> None:
        if self.composer not in COMPOSERS:
            raise ValueError(f"unknown composer {self.composer!r}; allowed: {', '.join(COMPOSERS)}")
        if not isinstance(self.steps, int) or self.steps < 1:
            raise ValueError(f"steps must be a positive int, got {self.steps!r}")
        if not isinstance(self.particles, int) or self.particles < 1:
            raise ValueError(f"particles must be a positive int, got {self.particles!r}")
        if not isinstance(self.mcmc_steps, int) or self.mcmc_steps < 0:
            raise ValueError(f"mcmc_steps must be an int >= 0, got {self.mcmc_steps!r}")
        if not self.eta > 0:
            raise ValueError(f"eta must be > 0, got {self.eta}")


@dataclasses.dataclass
class ComposeResult:
    """The composed sample and diagnostics, world frame.

    state: (B, K, T, 8) composed world states (particle 0 is the lead).
    progress: (B, K, T) composed progress (mean over streams) at the output, or None.
    weights: (B, K' in {1, K}, T, F, 7) the velocity weights of the last Euler step (flow,
        mcmc) or of the final mean (ensemble, and flow/mcmc without sample matching).
    stream_samples: (B, K, T, F, 8) each stream's own world sample (ensemble: its final
        sample; flow/mcmc: its one-step endpoint estimate at the last step, or its own
        final state without sample matching).
    states: intermediate (B, K, T, F', 8) states if ``keep_states``.
    nfe: network evaluations per stream.
    """

    state: torch.Tensor
    progress: torch.Tensor | None
    weights: torch.Tensor
    stream_samples: torch.Tensor
    states: list[torch.Tensor] | None
    nfe: int


# ---------------------------------------------------------------- helpers
def _evaluate(streams, Z: torch.Tensor, t: torch.Tensor) -> list[StreamEval]:
    """Stream f at Z[..., min(f, F'-1), :]. Z: (B, K, T, F', 8)."""
    last = Z.shape[-2] - 1
    return [s.evaluate(Z[..., min(f, last), :], t) for f, s in enumerate(streams)]


def _stack(evals: list[StreamEval]):
    v = torch.stack([e.velocity for e in evals], dim=-2)  # (B, K, T, F, 7)
    prog = None if any(e.progress is None for e in evals) else torch.stack([e.progress for e in evals], -1)
    lv = None if any(e.logvar is None for e in evals) else torch.stack([e.logvar for e in evals], -2)
    return v, prog, lv


def _expand(Z: torch.Tensor, F: int) -> torch.Tensor:
    return Z.expand(*Z.shape[:-2], F, Z.shape[-1])


def endpoint_estimates(Z: torch.Tensor, v: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """One-step endpoints ``x1_hat = z_t + (1 - t) v_f`` (rotation: q Exp((1-t) omega)).

    Z: (B, K, T, F', 8); v: (B, K, T, F, 7) -> (B, K, T, F, 8)."""
    return euler_step(_expand(Z, v.shape[-2]), v, 1.0 - t)


def weighted_state_mean(states: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Per-dimension weighted mean over streams.

    states: (B, K, T, F, 8) world; w: (B, K', T, F, 7), non-negative -> (B, K, T, 8).
    Poses: ``weighted_pose_mean`` (hemisphere-aligned Karcher mean); gripper: weighted average.
    """
    w = w.to(states.dtype).expand(*states.shape[:-1], 7)
    pose = g.weighted_pose_mean(states[..., :7], w[..., :6])
    wg = w[..., 6:]
    grip = (wg * states[..., 7:]).sum(-2) / wg.sum(-2).clamp_min(1e-12)
    return torch.cat([pose, grip], dim=-1)


def _weights(weighting: Weighting, Z, t, v, prog, lv, F):
    inputs = WeightInputs(progress=prog, logvar=lv,
                          endpoints=endpoint_estimates(Z, v, t) if weighting.needs == "endpoints" else None)
    return weighting(inputs, F)


def _group7(x: torch.Tensor) -> torch.Tensor:
    """(..., 3) per group [pos, rot, grip] -> (..., 7) per velocity dim."""
    p, r, gr = x[..., :1], x[..., 1:2], x[..., 2:]
    return torch.cat([p, p, p, r, r, r, gr], dim=-1)


def stream_scores(Z: torch.Tensor, v: torch.Tensor, t: torch.Tensor, mu: torch.Tensor,
                  std: torch.Tensor) -> torch.Tensor:
    """Each stream's score from its velocity (DESIGN.md, "Flow MCMC"), world units.

    Z: (B, K, T, F', 8); v: (B, K, T, F, 7) world velocities; t < 1; mu: (B, 1, T, F, 8)
    world prior means; std: (F, 3) world prior stds [pos, rot, gripper].
    Returns (B, K, T, F, 7): Euclidean ``-(z - t v - mu) / ((1-t) s^2)``; rotation
    ``-Log(q_mu^-1 q_z Exp(-t omega)) / ((1-t) s_r^2)`` in the body tangent at q_z.
    """
    F = v.shape[-2]
    Z = _expand(Z, F)
    var = _group7(std.to(Z.dtype) ** 2)  # (F, 7)
    x0_pos = Z[..., :3] - t * v[..., :3]
    x0_grip = Z[..., 7:] - t * v[..., 6:]
    x0_q = g.quat_mul(Z[..., 3:7], g.quat_exp(-t * v[..., 3:6]))
    d_rot = g.quat_log(g.quat_mul(g.quat_conj(mu[..., 3:7]), x0_q))
    diff = torch.cat([x0_pos - mu[..., :3], d_rot, x0_grip - mu[..., 7:]], dim=-1)
    return -diff / ((1.0 - t) * var)


def _prior_stats(streams):
    stats = [s.prior_world() for s in streams]
    mu = torch.stack([m for m, _ in stats], dim=-2)  # (B, 1, T, F, 8)
    std = torch.stack([s for _, s in stats], dim=0)  # (F, 3)
    return mu, std


# ---------------------------------------------------------------- composers
def compose(streams, weighting="exponential", cfg: ComposeConfig | None = None, *,
            generator: torch.Generator | None = None, **overrides) -> ComposeResult:
    """Compose F >= 2 streams into one world-frame sample.

    Args:
        streams: F >= 2 world-frame streams (``FrameStream``), stream 0 the source.
        weighting: a weighting name (``weights.WEIGHTINGS``), a ``Weighting``, or fixed
            weights (F,) / (..., F, G), G in {1, 2, 6, 7}.
        cfg: a ComposeConfig; keyword overrides replace its fields.
        generator: seeds every draw (prior noise, Langevin noise).

    Returns:
        ComposeResult; ``state`` is (B, K, T, 8) in world.
    """
    cfg = dataclasses.replace(cfg or ComposeConfig(), **overrides)
    weighting = make_weighting(weighting)
    streams = list(streams)
    F = len(streams)
    if F < 2:
        raise ValueError(f"composition needs F >= 2 streams, got {F}; pass a single stream straight through")
    K = cfg.particles
    if cfg.sample_matching:
        Z0 = streams[0].sample_prior_world(K, generator)[..., None, :]  # (B, K, T, 1, 8)
    else:
        Z0 = torch.stack([s.sample_prior_world(K, generator) for s in streams], dim=-2)
    if cfg.composer == "ensemble":
        return _ensemble(streams, weighting, cfg, Z0)
    steps, M = cfg.steps, 0
    if cfg.composer == "mcmc":
        M = cfg.mcmc_steps
    elif cfg.composer == "mcmc_matched_steps":
        steps = cfg.steps * (cfg.mcmc_steps + 1)
    return _flow(streams, weighting, cfg, Z0, steps, M, generator)


def _ensemble(streams, weighting, cfg, Z) -> ComposeResult:
    F = len(streams)
    ts = time_grid(cfg.steps, Z.dtype)
    states = [Z] if cfg.keep_states else None
    Z = _expand(Z, F)
    for i in range(cfg.steps):
        v, _, _ = _stack(_evaluate(streams, Z, ts[i]))
        Z = euler_step(Z, v, ts[i + 1] - ts[i])
        if states is not None:
            states.append(Z)
    one = ts[-1]
    v, prog, lv = _stack(_evaluate(streams, Z, one))
    _, w = _weights(weighting, Z, one, v, prog, lv, F)  # endpoints at t=1 are the samples
    return ComposeResult(state=weighted_state_mean(Z, w), progress=None if prog is None else prog.mean(-1),
                         weights=w, stream_samples=Z, states=states, nfe=cfg.steps + 1)


def _corrector(streams, weighting, cfg, Z, t, mu, std, generator) -> torch.Tensor:
    F = len(streams)
    s2 = (std.to(Z.dtype) ** 2).mean(0)  # (3,)
    c2 = s2 if cfg.data_scale is None else torch.tensor(cfg.data_scale, dtype=Z.dtype) ** 2
    h = _group7(cfg.eta * ((1 - t) ** 2 * s2 + t ** 2 * c2))  # (7,)
    for _ in range(cfg.mcmc_steps):
        v, prog, lv = _stack(_evaluate(streams, Z, t))
        w_score, _ = _weights(weighting, Z, t, v, prog, lv, F)
        score = (w_score * stream_scores(Z, v, t, mu, std)).sum(-2, keepdim=True)  # (B, K, T, 1, 7)
        eps = torch.randn(*Z.shape[:-1], 7, generator=generator, dtype=Z.dtype)
        frame = getattr(streams[0], "frame", None)
        if frame is not None:  # noise drawn in the source frame: the sampler stays equivariant
            eps = g.velocity_to_world(eps, frame[:, None, None, None].to(Z.dtype))
        Z = euler_step(Z, h * score + torch.sqrt(2 * h) * eps, 1.0)
    return Z


def _flow(streams, weighting, cfg, Z, steps, M, generator) -> ComposeResult:
    F = len(streams)
    matched = Z.shape[-2] == 1
    ts = time_grid(steps, Z.dtype)
    states = [Z] if cfg.keep_states else None
    mu, std = _prior_stats(streams) if M else (None, None)
    nfe = 0
    w = endpoints = None
    for i in range(steps):
        t = ts[i]
        if M and float(t) < 1.0:
            Z = _corrector(streams, weighting, cfg, Z, t, mu, std, generator)
            nfe += M
        v, prog, lv = _stack(_evaluate(streams, Z, t))
        nfe += 1
        endpoints = endpoint_estimates(Z, v, t)
        _, w = weighting(WeightInputs(progress=prog, logvar=lv, endpoints=endpoints), F)
        Z = euler_step(Z, (w * v).sum(-2, keepdim=True), ts[i + 1] - t)
        if states is not None:
            states.append(Z)
    prog_out = None
    if cfg.final_heads or not matched:
        one = ts[-1]
        v, prog, lv = _stack(_evaluate(streams, Z, one))
        nfe += 1
        prog_out = None if prog is None else prog.mean(-1)
        if not matched:
            _, w = _weights(weighting, Z, one, v, prog, lv, F)
    if matched:
        out = Z[..., 0, :]
    else:
        out, endpoints = weighted_state_mean(Z, w), Z
    return ComposeResult(state=out, progress=prog_out, weights=w, stream_samples=endpoints,
                         states=states, nfe=nfe)


