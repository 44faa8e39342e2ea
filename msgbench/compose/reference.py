"""The reference composers: the DESIGN.md maths written out plainly, in the streams' dtype.

Every stream is evaluated through its own ``evaluate`` (world state in, world velocity
out) and every rotation goes through ``msgbench.geometry``. ``composers.compose`` runs
the fused version (``fused``) by default; this one is what it is tested against
(``compose(..., impl="reference")``), and what runs for streams that are not
:class:`~msgbench.compose.streams.FrameStream`.
"""

from __future__ import annotations

import torch

import msgbench.geometry as g
from msgbench.compose.config import ComposeResult
from msgbench.compose.streams import MixturePrior, StreamEval
from msgbench.compose.weights import Weighting, WeightInputs
from msgbench.policy import rng
from msgbench.policy.flow import euler_step, time_grid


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


def responsibilities(diff: torch.Tensor, var_t: torch.Tensor) -> torch.Tensor:
    """Component probabilities of a chunk from its offsets to the M components.

    diff: (B, K, T, M, 7) offsets ``(1-t) (x0_hat - mu_k)`` of the state from each
    component's time-t mean (rotation: body tangent); var_t: (7,) that marginal's variance.
    Returns (B, K, 1, M, 1): softmax over M of ``-1/2 sum_{T, dims} diff^2 / var_t`` (equal
    component weights; one component per chunk, so the log densities add over T)."""
    logits = -0.5 * (diff.square() / var_t).sum(-1, keepdim=True).sum(2, keepdim=True)
    return torch.softmax(logits, dim=-2)


def mixture_scores(Z: torch.Tensor, v: torch.Tensor, t: torch.Tensor, mus: list[torch.Tensor],
                   std: torch.Tensor, data_scale: torch.Tensor | None = None) -> torch.Tensor:
    """Each stream's score under a Gaussian-mixture prior, world units: an APPROXIMATION.

    For x0 ~ sum_k pi_k N(mu_k, s^2) and the linear path the exact score is
    ``-(z - t E[x1|z] - (1-t) E[mu|z]) / ((1-t)^2 s^2) = -(E[x0|z] - E[mu|z]) / ((1-t) s^2)``;
    v gives E[x0|z] = x0_hat = z - t v, but not E[mu|z] (DESIGN.md, "Flow MCMC"). We take
    ``E[mu|z] ~ sum_k r_k mu_k``: the component means, entering the score scaled by
    (1 - t), weighted by the responsibilities r_k of z under each component's time-t
    marginal with the data replaced by N(x1_hat, c^2), x1_hat = z + (1-t) v the stream's
    own endpoint estimate: ``r_k ∝ N(z; (1-t) mu_k + t x1_hat, sigma_t^2)``, sigma_t^2 =
    (1-t)^2 s^2 + t^2 c^2 (the corrector's sigma_t, c the data scale, default s). Since
    ``z - (1-t) mu_k - t x1_hat = (1-t) (x0_hat - mu_k)``, only x0_hat is needed. The score
    is the r-weighted sum of the Gaussian component scores of :func:`stream_scores`; for
    rotations, the r-weighted body-tangent offsets ``sum_k r_k Log(q_mu_k^-1 x0_hat)``.

    It is exact at t = 0 and for one component (then it is :func:`stream_scores`). Where
    the components' time-t marginals overlap (t near 1), r_k is a guess: the true one
    depends on the data, which v does not reveal.

    Z: (B, K, T, F', 8); v: (B, K, T, F, 7) world velocities; t < 1; mus: F tensors
    (B, 1, T, M_f, 8) of world component means; std: (F, 3) [pos, rot, gripper];
    data_scale: (3,) c, or None for each stream's own prior std.
    Returns (B, K, T, F, 7).
    """
    F = v.shape[-2]
    Z = _expand(Z, F)
    out = []
    for f, mu in enumerate(mus):
        var = _group7(std[f].to(Z.dtype) ** 2)  # (7,)
        c2 = var if data_scale is None else _group7(data_scale.to(Z.dtype) ** 2)
        z, vf = Z[..., f, :], v[..., f, :]
        x0_pos = (z[..., :3] - t * vf[..., :3])[..., None, :]
        x0_grip = (z[..., 7:] - t * vf[..., 6:])[..., None, :]
        x0_q = g.quat_mul(z[..., 3:7], g.quat_exp(-t * vf[..., 3:6]))[..., None, :]
        d_rot = g.quat_log(g.quat_mul(g.quat_conj(mu[..., 3:7]), x0_q))
        diff = torch.cat([x0_pos - mu[..., :3], d_rot, x0_grip - mu[..., 7:]], dim=-1)  # (B, K, T, M, 7)
        # APPROXIMATION (see the docstring): E[mu | z] from responsibilities under N(x1_hat, c^2) data
        r = responsibilities((1.0 - t) * diff, (1.0 - t) ** 2 * var + t ** 2 * c2)
        out.append(-(r * diff).sum(-2) / ((1.0 - t) * var))
    return torch.stack(out, dim=-2)


def has_mixture_prior(streams) -> bool:
    """Whether any stream's prior is a :class:`~msgbench.compose.streams.MixturePrior`."""
    return any(isinstance(getattr(s, "prior", None), MixturePrior) for s in streams)


def _prior_stats(streams):
    """World prior means and stds (F, 3): (B, 1, T, F, 8) for Gaussian priors; F tensors
    (B, 1, T, M_f, 8) of component means when any prior is a mixture."""
    if has_mixture_prior(streams):
        stats = [s.prior_components_world() for s in streams]
        return [m for m, _ in stats], torch.stack([s for _, s in stats], dim=0)
    stats = [s.prior_world() for s in streams]
    mu = torch.stack([m for m, _ in stats], dim=-2)  # (B, 1, T, F, 8)
    std = torch.stack([s for _, s in stats], dim=0)  # (F, 3)
    return mu, std


def _scores(Z, v, t, mu, std, data_scale):
    if isinstance(mu, list):
        return mixture_scores(Z, v, t, mu, std, data_scale)
    return stream_scores(Z, v, t, mu, std)


# ---------------------------------------------------------------- composers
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
    c = None if cfg.data_scale is None else torch.tensor(cfg.data_scale, dtype=Z.dtype)
    c2 = s2 if c is None else c ** 2
    h = _group7(cfg.eta * ((1 - t) ** 2 * s2 + t ** 2 * c2))  # (7,)
    for _ in range(cfg.mcmc_steps):
        v, prog, lv = _stack(_evaluate(streams, Z, t))
        w_score, _ = _weights(weighting, Z, t, v, prog, lv, F)
        score = (w_score * _scores(Z, v, t, mu, std, c)).sum(-2, keepdim=True)  # (B, K, T, 1, 7)
        eps = rng.randn(*Z.shape[:-1], 7, generator=generator, dtype=Z.dtype)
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




def compose_reference(streams, weighting: Weighting, cfg, generator) -> ComposeResult:
    """``composers.compose`` after its checks: F >= 2 streams, a Weighting, a ComposeConfig."""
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
