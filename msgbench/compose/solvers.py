"""The composers' control flow, written once over a backend (``backend``).

Every composer works on world states Z (B, K, T, F', 8): F' = 1 with sample matching (one
shared state), F' = F without (one state per stream; stream f reads Z[..., min(f, F'-1), :]).

- z0: with sample matching, one draw from stream 0's prior mapped to world and read by
  every stream in its own frame; without, each stream's own draw.
- ensemble: each stream integrates its own velocity in its own model units (a left frame
  change commutes with the Euler step: positions are affine, body-frame rotation
  increments do not change), then the F world samples are combined by the weighted
  per-dimension mean (``mean``), weighted by the heads at t = 1.
- flow: every Euler step moves the state(s) with the composed world velocity
  ``sum_f w_f v_f(z_f)``; without matching, the output is the weighted mean of the F final
  states. mcmc adds, at every flow time t < 1, M annealed Langevin corrector steps with the
  composed score (``scores``); mcmc_matched_steps is flow with steps * (M + 1) steps, the
  same number of network evaluations.

The loop runs in ``backend.dtype``; z0, the final weights and the result are in
``backend.out`` (the priors' dtype). One-step endpoint estimates ``z_t + (1 - t) v_f`` are
computed only where a weighting reads them, and at the last step (the diagnostics' stream
samples). ``nfe`` counts network evaluations per stream; at t = 1 only the heads are read.
"""

from __future__ import annotations

import torch

from msgbench.compose.backend import HEADS, Backend
from msgbench.compose.config import COMPOSER_RULES, ComposeConfig, ComposeResult
from msgbench.compose.mean import weighted_state_mean
from msgbench.compose.scores import PriorScores, group_to_dims
from msgbench.compose.weights import Weighting, WeightInputs
from msgbench.policy import rng


def flow_times(steps: int) -> list[float]:
    """steps + 1 flow times i / steps, as floats (the backends cache their tensors)."""
    return [i / steps for i in range(steps + 1)]


def initial_states(backend: Backend, K: int, matched: bool, generator: rng.Generator) -> torch.Tensor:
    """World z0 in the priors' dtype: (B, K, T, 1, 8) matched, else (B, K, T, F, 8)."""
    streams = backend.streams[:1] if matched else backend.streams
    local = torch.stack([s.prior.sample(K, generator, quat=backend.quat) for s in streams], dim=-2)
    return backend.to_world(local)[..., :local.shape[-2], :]  # matched: stream 0's draw, in stream 0's map


class Solver:
    """One composition call: the backend, the weighting and the config, and the steps every
    composer is made of."""

    def __init__(self, backend: Backend, weighting: Weighting, cfg: ComposeConfig, generator: rng.Generator):
        self.backend, self.weighting, self.cfg, self.generator = backend, weighting, cfg, generator
        self.nfe = 0

    def run(self) -> ComposeResult:
        cfg = self.cfg
        Z0 = initial_states(self.backend, cfg.particles, cfg.sample_matching, self.generator)
        rule = COMPOSER_RULES[cfg.composer]
        if rule.loop == "ensemble":
            return self.ensemble(Z0)
        return self.flow(Z0, rule.flow_steps(cfg.steps, cfg.mcmc_steps), cfg.mcmc_steps if rule.corrector else 0)

    # ------------------------------------------------------------ pieces
    def fields(self, zm: torch.Tensor, t: float, heads: tuple, velocity: bool = True):
        """``backend.evaluate``, counted: one network evaluation per stream."""
        self.nfe += 1
        return self.backend.evaluate(zm, t, heads=heads, velocity=velocity)

    def world(self, Z: torch.Tensor, t: float, velocity: bool = True):
        """The fields at world states Z (B, K, T, F', 8): world velocities (B, K, T, F, 7) (None
        unless ``velocity``), progress and logvar (model units). In the loop only the head
        the weighting reads is collected; at t = 1 (no velocity) both."""
        b = self.backend
        heads = (self.weighting.needs,) if velocity else HEADS
        v, prog, lv = self.fields(b.to_model(Z), t, heads, velocity)
        return None if v is None else b.velocity_to_world(v), prog, lv

    def weights(self, Z: torch.Tensor, v: torch.Tensor, t: float, prog, lv, endpoints=None):
        """(score weights, velocity weights), each (..., F, 7) in the loop's dtype."""
        b, need = self.backend, self.weighting.needs
        if need == "endpoints" and endpoints is None:
            endpoints = b.euler(Z, v, 1.0 - t)
        lv_world = b.logvar_to_world(lv) if need == "logvar" and lv is not None else None
        ws, wv = self.weighting(WeightInputs(progress=prog, logvar=lv_world, endpoints=endpoints), b.F)
        return ws.to(b.device, b.dtype), wv.to(b.device, b.dtype)  # fixed weights come as they were given

    def final_weights(self, samples: torch.Tensor, prog, lv) -> torch.Tensor:
        """Velocity weights (..., F, 7) of the final mean, in the output dtype, from the heads
        at t = 1 and the F world samples (B, K, T, F, 8) as the endpoints; on the backend's device."""
        b = self.backend
        lv_world = None if lv is None else b.logvar_to_world(lv.to(b.out))
        prog = None if prog is None else prog.to(b.out)
        return self.weighting(WeightInputs(progress=prog, logvar=lv_world, endpoints=samples), b.F)[1].to(b.device)

    def result(self, state, progress, weights, samples, states) -> ComposeResult:
        def cast(x):
            return None if x is None else x.to(self.backend.out)

        return ComposeResult(state=cast(state), progress=cast(progress), weights=cast(weights),
                             stream_samples=cast(samples), states=None if states is None else [cast(s) for s in states],
                             nfe=self.nfe)

    # ------------------------------------------------------------ composers
    def ensemble(self, Z0: torch.Tensor) -> ComposeResult:
        """Each stream integrated alone from z0 (B, K, T, F', 8), then the weighted mean."""
        b, steps = self.backend, self.cfg.steps
        zm = b.to_model(Z0).to(b.dtype)  # (B, K, T, F, 8): each stream in its own units
        ts = flow_times(steps)
        kept = [] if self.cfg.keep_states else None
        for i in range(steps):
            v, _, _ = self.fields(zm, ts[i], ())
            zm = b.euler(zm, v, ts[i + 1] - ts[i])
            if kept is not None:
                kept.append(zm)
        _, prog, lv = self.fields(zm, 1.0, HEADS, velocity=False)  # heads only
        Z = b.to_world(zm.to(b.out))  # the world samples, in the output dtype
        w = self.final_weights(Z, prog, lv)
        states = None if kept is None else [Z0] + [b.to_world(s.to(b.out)) for s in kept]
        progress = None if prog is None else prog.mean(-1)
        return self.result(weighted_state_mean(Z, w, quat=b.quat), progress, w, Z, states)

    def corrector(self, Z: torch.Tensor, t: float, scores: PriorScores) -> torch.Tensor:
        """M Langevin steps at flow time t < 1: ``z <- z Exp(h score + sqrt(2h) eps)``, the noise
        drawn in the source frame, ``h = eta sigma_t^2``, ``sigma_t^2 = (1-t)^2 s^2 + t^2 c^2``
        per group (s^2: the streams' mean prior variance; c: the data scale, default s)."""
        b, cfg = self.backend, self.cfg
        s2 = (scores.std ** 2).mean(0)  # (3,) float64
        c2 = s2 if cfg.data_scale is None else torch.tensor(cfg.data_scale, dtype=torch.float64, device=s2.device) ** 2
        h = group_to_dims(cfg.eta * ((1 - t) ** 2 * s2 + t ** 2 * c2))  # (7,)
        noise = b.source_noise((2 * h).sqrt())
        h, scale = h.to(b.dtype), scores.scale(t)
        for _ in range(cfg.mcmc_steps):
            v, prog, lv = self.world(Z, t)
            w_score, _ = self.weights(Z, v, t, prog, lv)
            score = (w_score * scores(Z, v, t, scale)).sum(-2, keepdim=True)  # (B, K, T, 1, 7)
            eps = rng.randn(*Z.shape[:-1], 7, generator=self.generator, dtype=b.out, device=Z.device).to(b.dtype)
            Z = b.euler(Z, h * score + noise(eps), 1.0)
        return Z

    def flow(self, Z0: torch.Tensor, steps: int, M: int) -> ComposeResult:
        """The composed velocity integrated from z0 (B, K, T, F', 8) in ``steps`` Euler steps,
        with M corrector steps before each step at t < 1 (M = 0: plain flow)."""
        b, cfg = self.backend, self.cfg
        matched = Z0.shape[-2] == 1
        Z = Z0.to(b.dtype)
        ts = flow_times(steps)
        kept = [] if cfg.keep_states else None
        scores = PriorScores.of(b, cfg.data_scale) if M else None
        w = endpoints = None
        for i in range(steps):
            t = ts[i]
            if M and t < 1.0:
                Z = self.corrector(Z, t, scores)
            v, prog, lv = self.world(Z, t)
            if i == steps - 1 or self.weighting.needs == "endpoints":
                endpoints = b.euler(Z, v, 1.0 - t)
            _, w = self.weights(Z, v, t, prog, lv, endpoints)
            Z = b.euler(Z, (w * v).sum(-2, keepdim=True), ts[i + 1] - t)
            if kept is not None:
                kept.append(Z)
        states = None if kept is None else [Z0] + kept
        progress = None
        if cfg.final_heads or not matched:
            _, prog, lv = self.world(Z, 1.0, velocity=False)  # at t = 1 only the heads are read
            progress = None if prog is None else prog.mean(-1)
            if not matched:
                samples = Z.to(b.out)
                w = self.final_weights(samples, prog, lv)
                return self.result(weighted_state_mean(samples, w, quat=b.quat), progress, w, samples, states)
        return self.result(Z[..., 0, :], progress, w, endpoints, states)


def solve(backend: Backend, weighting: Weighting, cfg: ComposeConfig, generator: rng.Generator) -> ComposeResult:
    """Compose the backend's streams as ``cfg`` says."""
    return Solver(backend, weighting, cfg, generator).run()
