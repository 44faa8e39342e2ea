"""The fused composers: ``reference``'s maths with the per-step overhead taken out.

What changes (and why it is the same maths):

- Every frame change of F streams is ONE batched matmul. With the frame's rotation R,
  translation p, the quaternion q_f and the stream's normaliser (shift, alpha), the
  world -> model map of a state [pos, quat, gripper] is affine and block-diagonal:
  ``pos_m = R^T (pos - p - R shift) / alpha``, ``quat_m = L(q_f^-1) quat`` (L: left
  quaternion multiplication, linear), gripper unchanged. Its inverse and the velocity
  map ``v_world = blockdiag(alpha R, I_3, 1) v_model`` are precomputed once per call.
- The hot loop runs in the fields' dtype (float32 for trained networks, whose outputs
  are float32 anyway); the world result, weights and diagnostics come back in the
  prior's dtype (float64), mapped from the loop's states in that dtype.
- The ensemble integrates each stream in its own model coordinates and maps to world
  once at the end: a left frame change commutes with the Euler step (positions are
  affine, body-frame rotation increments are unchanged by it).
- Rotations use ``kernels`` (a few tensor ops each, no validation in the loop); random
  draws are made in the same order, shape and dtype as ``reference``, so both paths
  see the same noise.
"""

from __future__ import annotations

import torch

import msgbench.geometry as g
from msgbench.compose import kernels as k
from msgbench.compose.batched import evaluate_fields
from msgbench.compose.config import ComposeResult
from msgbench.compose.streams import FrameStream, MixturePrior
from msgbench.compose.weights import Weighting, WeightInputs
from msgbench.policy import rng


def supports(streams) -> bool:
    """The fused path needs FrameStreams (frame, normaliser and Gaussian prior known) of one batch."""
    return all(isinstance(s, FrameStream) for s in streams) and len({s.frame.shape[0] for s in streams}) == 1


def _block(*blocks: torch.Tensor) -> torch.Tensor:
    """Block-diagonal matrices from (B, F, n_i, n_i) blocks."""
    lead = blocks[0].shape[:-2]
    n = sum(b.shape[-1] for b in blocks)
    out = blocks[0].new_zeros(*lead, n, n)
    i = 0
    for b in blocks:
        m = b.shape[-1]
        out[..., i:i + m, i:i + m] = b
        i += m
    return out


class FrameMaps:
    """The F streams' world <-> model maps, built once per call in float64.

    ``get`` hands them out transposed for row vectors, shaped (B, 1, 1, F, n, n) so that
    they broadcast over states (B, K, T, F', n) as ``z @ A + c``, in the dtype asked for.
    The unit rules are ``policy.units``' (velocity x alpha, logvar + 2 log alpha), folded
    into the matrices; the tests hold this path equal to the reference, which calls units.
    """

    def __init__(self, streams: list[FrameStream]):
        d = torch.float64
        frames = torch.stack([s.frame.to(d) for s in streams], dim=1)  # (B, F, 7)
        B, F = frames.shape[:2]
        R = g.quat_to_matrix(frames[..., 3:])  # (B, F, 3, 3)
        alpha = torch.tensor([s.norm.alpha for s in streams], dtype=d)[None, :, None, None]
        shift = torch.tensor([s.norm.shift for s in streams], dtype=d)[None]  # (1, F, 3)
        one = torch.ones(B, F, 1, 1, dtype=d)
        eye3 = torch.eye(3, dtype=d).expand(B, F, 3, 3)
        L = k.left_matrix(frames[..., 3:])  # q_f * .
        # world position of the model-unit origin
        origin = frames[..., :3] + (R @ shift.expand(B, F, 3)[..., None])[..., 0]
        zero5 = torch.zeros(B, F, 5, dtype=d)
        # column-vector forms, then transposed for rows
        to_world = _block(alpha * R, L, one)
        to_model = _block(R.transpose(-1, -2) / alpha, L.transpose(-1, -2), one)  # L(q^-1) = L(q)^T
        c_world = torch.cat([origin, zero5], -1)
        c_model = -(to_model[..., :3, :3] @ origin[..., None])[..., 0]
        c_model = torch.cat([c_model, zero5], -1)
        self._mats = {
            "to_world": to_world, "c_world": c_world, "to_model": to_model, "c_model": c_model,
            "vel": _block(alpha * R, eye3, one[..., :1, :1]),
            "rot2": R.square(),  # diag(R S R^T) = (R o R) diag(S)
            "src": _block(R[:, :1], torch.eye(4, dtype=d).expand(B, 1, 4, 4)),  # source frame, noise
        }
        self.log_a2 = (2 * alpha.log()).reshape(F)
        self._cast: dict = {}

    def get(self, name: str, dtype: torch.dtype) -> torch.Tensor:
        """A map, transposed and shaped (B, 1, 1, F, ...) for row vectors, in ``dtype``."""
        key = (name, dtype)
        if key not in self._cast:
            m = self._mats[name]
            m = m.transpose(-1, -2) if m.ndim == 4 else m
            self._cast[key] = m[:, None, None].to(dtype)
        return self._cast[key]

    def affine(self, z: torch.Tensor, name: str) -> torch.Tensor:
        """(B, K, T, F' in {1, F}, 8) states -> (B, K, T, F, 8) through ``to_model`` / ``to_world``."""
        A, c = self.get(name, z.dtype), self.get("c_" + name.split("_")[1], z.dtype)
        return (z.unsqueeze(-2) @ A).squeeze(-2) + c

    def velocity(self, v: torch.Tensor) -> torch.Tensor:
        """(B, K, T, F, 7) model-unit velocities -> world."""
        return (v.unsqueeze(-2) @ self.get("vel", v.dtype)).squeeze(-2)

    def logvar(self, lv: torch.Tensor, streams) -> torch.Tensor:
        """(B, K, T, F, L) model-unit logvars -> world units and frame (``FrameStream.logvar_to_world``)."""
        L = lv.shape[-1]
        if L not in (2, 6):
            raise ValueError(f"stream {streams[0].name}: logvar must have 6 or 2 dims, got {L}")
        lin = lv[..., :3 if L == 6 else 1] + self.log_a2.to(lv.dtype)[:, None]
        if L == 6:
            lin = (lin.exp().unsqueeze(-2) @ self.get("rot2", lv.dtype)).squeeze(-2).log()
        return torch.cat([lin, lv[..., lin.shape[-1]:]], dim=-1)


# ---------------------------------------------------------------- shared pieces
def _work_dtype(streams) -> torch.dtype:
    """The loop runs in the lowest precision any field computes in (it limits the result anyway)."""
    dtypes = {s.dtype for s in streams}
    return torch.float32 if torch.float32 in dtypes else streams[0].prior.dtype


def _prior_sample(prior, K: int, generator) -> torch.Tensor:
    """``GaussianPrior.sample`` / ``MixturePrior.sample``: the same draws, rotations through
    ``kernels``. (B, K, T, 8) model units."""
    m = prior.pick(K, generator) if isinstance(prior, MixturePrior) else prior.particle_means()
    B, _, T, _ = m.shape
    eps = rng.randn(B, K, T, 7, generator=generator, dtype=prior.dtype)
    q = k.quat_mul(m[..., 3:7], k.quat_exp(prior.rot_std * eps[..., 3:6]))
    return torch.cat([m[..., :3] + prior.pos_std * eps[..., :3], q, m[..., 7:] + prior.grip_std * eps[..., 6:]], -1)


def _initial(streams, maps: FrameMaps, K: int, matched: bool, generator) -> torch.Tensor:
    """World z0 in the prior's dtype: (B, K, T, 1, 8) matched, else (B, K, T, F, 8)."""
    if matched:
        z = _prior_sample(streams[0].prior, K, generator)[..., None, :]
        return maps.affine(z, "to_world")[..., :1, :]
    z = torch.stack([_prior_sample(s.prior, K, generator) for s in streams], dim=-2)
    return maps.affine(z, "to_world")


class _Fields:
    """The streams' fields seen from world, in the loop dtype."""

    def __init__(self, streams, maps: FrameMaps, weighting: Weighting, dtype: torch.dtype):
        self.streams, self.maps, self.weighting, self.dtype = streams, maps, weighting, dtype
        self.F = len(streams)
        self._t: dict = {}

    def time(self, t: float) -> torch.Tensor:
        if t not in self._t:
            self._t[t] = torch.tensor(t, dtype=self.dtype)
        return self._t[t]

    def world(self, Z: torch.Tensor, t: float, velocity: bool = True):
        """At world states Z (B, K, T, F', 8): world velocities (B, K, T, F, 7) (None unless
        ``velocity``), progress, logvar."""
        heads = ("progress", "logvar") if not velocity else (self.weighting.needs,)  # in the loop: what weights read
        v, prog, lv = evaluate_fields(self.streams, self.maps.affine(Z, "to_model"), self.time(t), heads=heads,
                                      velocity=velocity)
        return None if v is None else self.maps.velocity(v), prog, lv

    def weights(self, Z: torch.Tensor, v: torch.Tensor, t: float, prog, lv, endpoints=None):
        """(score weights, velocity weights), each (..., F, 7), as ``Weighting.__call__``."""
        need = self.weighting.needs
        if need == "endpoints" and endpoints is None:
            endpoints = k.euler(Z, v, 1.0 - t)
        lv_world = self.maps.logvar(lv, self.streams) if need == "logvar" and lv is not None else None
        ws, wv = self.weighting(WeightInputs(progress=prog, logvar=lv_world, endpoints=endpoints), self.F)
        return ws.to(self.dtype), wv.to(self.dtype)


def _result(state, prog, w, samples, states, nfe, out: torch.dtype) -> ComposeResult:
    cast = (lambda x: None if x is None else x.to(out))  # noqa: E731
    return ComposeResult(state=cast(state), progress=cast(prog), weights=cast(w), stream_samples=cast(samples),
                         states=None if states is None else [cast(s) for s in states], nfe=nfe)


def _time_grid(steps: int) -> list[float]:
    return [i / steps for i in range(steps + 1)]


# ---------------------------------------------------------------- composers
def compose_fused(streams, weighting: Weighting, cfg, generator) -> ComposeResult:
    """``composers.compose`` after its checks, for FrameStreams (see :func:`supports`)."""
    out = streams[0].prior.dtype
    work = _work_dtype(streams)
    maps = FrameMaps(streams)
    Z0 = _initial(streams, maps, cfg.particles, cfg.sample_matching, generator)
    fields = _Fields(streams, maps, weighting, work)
    if cfg.composer == "ensemble":
        return _ensemble(fields, cfg, Z0, out)
    steps, M = cfg.steps, 0
    if cfg.composer == "mcmc":
        M = cfg.mcmc_steps
    elif cfg.composer == "mcmc_matched_steps":
        steps = cfg.steps * (cfg.mcmc_steps + 1)
    return _flow(fields, cfg, Z0, steps, M, generator, out)


def _ensemble(fields: _Fields, cfg, Z0: torch.Tensor, out: torch.dtype) -> ComposeResult:
    maps, F = fields.maps, fields.F
    zm = maps.affine(Z0, "to_model").to(fields.dtype)  # (B, K, T, F, 8): each stream in its own units
    ts = _time_grid(cfg.steps)
    kept = [] if cfg.keep_states else None
    for i in range(cfg.steps):
        v, _, _ = evaluate_fields(fields.streams, zm, fields.time(ts[i]), heads=())
        zm = k.euler(zm, v, ts[i + 1] - ts[i])
        if kept is not None:
            kept.append(zm)
    _, prog, lv = evaluate_fields(fields.streams, zm, fields.time(1.0), velocity=False)  # heads only
    Z = maps.affine(zm.to(out), "to_world")  # the world samples, in the output dtype
    lv_world = None if lv is None else maps.logvar(lv.to(out), fields.streams)
    _, w = fields.weighting(WeightInputs(progress=None if prog is None else prog.to(out), logvar=lv_world,
                                         endpoints=Z), F)
    states = None if kept is None else [Z0] + [maps.affine(s.to(out), "to_world") for s in kept]
    return _result(k.weighted_state_mean(Z, w), None if prog is None else prog.mean(-1), w, Z, states,
                   cfg.steps + 1, out)


def _prior_world(fields: _Fields, dtype: torch.dtype):
    """World prior means (B, K', T, F, 8) (K' = 1, or K per-particle means) and stds (F, 3),
    as ``reference._prior_stats``."""
    streams = fields.streams
    mean = torch.stack([s.prior.particle_means() for s in streams], dim=-2).to(torch.float64)
    mu = fields.maps.affine(mean, "to_world").to(dtype)
    std = torch.tensor([[s.prior.pos_std * s.norm.alpha, s.prior.rot_std, s.prior.grip_std] for s in streams],
                       dtype=torch.float64)
    return mu, std


def _prior_components_world(fields: _Fields, dtype: torch.dtype):
    """World component means (B, 1, T, F, M, 8), M the most components of any stream (a
    Gaussian prior is one), a mask (F, M) of the real ones, and stds (F, 3), as
    ``reference._prior_stats`` under a mixture."""
    streams = fields.streams
    local = [s.prior.means if isinstance(s.prior, MixturePrior) else s.prior.mean[:, None] for s in streams]
    M = max(m.shape[1] for m in local)
    mask = torch.zeros(len(streams), M, dtype=torch.bool)
    padded = []
    for f, m in enumerate(local):  # pad with copies of the first component, masked out below
        mask[f, :m.shape[1]] = True
        padded.append(torch.cat([m, m[:, :1].expand(-1, M - m.shape[1], -1, -1)], dim=1))
    means = torch.stack(padded, dim=-2).to(torch.float64)  # (B, M, T, F, 8): M where affine maps K
    mu = fields.maps.affine(means, "to_world").permute(0, 2, 3, 1, 4)[:, None].to(dtype)
    std = torch.tensor([[s.prior.pos_std * s.norm.alpha, s.prior.rot_std, s.prior.grip_std] for s in streams],
                       dtype=torch.float64)
    return mu, mask, std


def _group7(x: torch.Tensor) -> torch.Tensor:
    return x[..., [0, 0, 0, 1, 1, 1, 2]]


class _Scores:
    """Each stream's score from its velocity (``reference.stream_scores``) with the prior
    means' left multiplications precomputed."""

    def __init__(self, mu: torch.Tensor, std: torch.Tensor, dtype: torch.dtype):
        self.mu_pos, self.mu_grip = mu[..., :3], mu[..., 7:]
        self.L = k.left_matrix(k.quat_conj(mu[..., 3:7])).transpose(-1, -2)  # q_mu^-1 * ., rows
        self.var = _group7(std ** 2).to(dtype)  # (F, 7)

    def scale(self, t: float) -> torch.Tensor:
        """(F, 7) ``-1 / ((1 - t) s^2)``: the same for the M corrector steps at one flow time."""
        return -1.0 / ((1.0 - t) * self.var)

    def __call__(self, Z: torch.Tensor, v: torch.Tensor, t: float, scale: torch.Tensor) -> torch.Tensor:
        tv = t * v
        x0_pos = Z[..., :3] - tv[..., :3] - self.mu_pos
        x0_grip = Z[..., 7:] - tv[..., 6:] - self.mu_grip
        x0_q = k.quat_mul(Z[..., 3:7], k.quat_exp(-tv[..., 3:6]))
        d_rot = k.quat_log((x0_q.unsqueeze(-2) @ self.L).squeeze(-2))
        return torch.cat([x0_pos, d_rot, x0_grip], dim=-1) * scale


class _MixtureScores(_Scores):
    """``reference.mixture_scores``, F streams at once: an APPROXIMATION of the score under
    a mixture prior. ``E[mu | z]`` is replaced by the component means weighted by the
    responsibilities of z under each component's time-t marginal, N((1-t) mu_k + t x1_hat,
    sigma_t^2) with sigma_t^2 = (1-t)^2 s^2 + t^2 c^2; the score is the responsibility-
    weighted sum of the Gaussian component scores. Means mu: (B, 1, T, F, M, 8); mask
    (F, M) marks the real components; data_scale: c (3,) or None (each stream's s)."""

    def __init__(self, mu: torch.Tensor, mask: torch.Tensor, std: torch.Tensor, data_scale, dtype: torch.dtype):
        super().__init__(mu, std, dtype)
        self.log_mask = torch.zeros(mask.shape, dtype=dtype).masked_fill(~mask, float("-inf"))  # padding: r = 0
        var = _group7(std ** 2)  # (F, 7) float64
        self._var64 = var
        self._c2 = var if data_scale is None else _group7(torch.tensor(data_scale, dtype=torch.float64) ** 2)
        self._resp: dict = {}

    def resp_scale(self, t: float) -> torch.Tensor:
        """(F, 1, 7) ``(1-t)^2 / sigma_t^2``: the responsibilities' precision on x0_hat - mu_k."""
        if t not in self._resp:
            prec = (1.0 - t) ** 2 / ((1.0 - t) ** 2 * self._var64 + t ** 2 * self._c2)
            self._resp[t] = prec[:, None].to(self.var.dtype)
        return self._resp[t]

    def __call__(self, Z: torch.Tensor, v: torch.Tensor, t: float, scale: torch.Tensor) -> torch.Tensor:
        tv = t * v
        x0_pos = (Z[..., :3] - tv[..., :3]).unsqueeze(-2) - self.mu_pos  # (B, K, T, F, M, 3)
        x0_grip = (Z[..., 7:] - tv[..., 6:]).unsqueeze(-2) - self.mu_grip
        x0_q = k.quat_mul(Z[..., 3:7], k.quat_exp(-tv[..., 3:6]))  # (B, K, T, F, 4)
        d_rot = k.quat_log((x0_q[..., None, None, :] @ self.L).squeeze(-2))
        diff = torch.cat([x0_pos, d_rot, x0_grip], dim=-1)  # (B, K, T, F, M, 7)
        # APPROXIMATION: responsibilities under N(x1_hat, c^2) data, one component per chunk (sum over T)
        logits = -0.5 * (diff.square() * self.resp_scale(t)).sum(-1).sum(2, keepdim=True) + self.log_mask
        r = torch.softmax(logits, dim=-1).unsqueeze(-1)  # (B, K, 1, F, M, 1)
        return (r * diff).sum(-2) * scale


def _corrector(fields: _Fields, cfg, Z, t: float, scores: _Scores, std, generator, out) -> torch.Tensor:
    s2 = (std ** 2).mean(0)  # (3,) float64
    c2 = s2 if cfg.data_scale is None else torch.tensor(cfg.data_scale, dtype=torch.float64) ** 2
    h = _group7(cfg.eta * ((1 - t) ** 2 * s2 + t ** 2 * c2))  # (7,)
    noise = (fields.maps.get("src", torch.float64) * (2 * h).sqrt()).to(fields.dtype)  # rotate, then scale
    h, scale = h.to(fields.dtype), scores.scale(t)
    for _ in range(cfg.mcmc_steps):
        v, prog, lv = fields.world(Z, t)
        w_score, _ = fields.weights(Z, v, t, prog, lv)
        score = (w_score * scores(Z, v, t, scale)).sum(-2, keepdim=True)  # (B, K, T, 1, 7)
        eps = rng.randn(*Z.shape[:-1], 7, generator=generator, dtype=out).to(fields.dtype)
        Z = k.euler(Z, h * score + (eps.unsqueeze(-2) @ noise).squeeze(-2), 1.0)
    return Z


def _flow(fields: _Fields, cfg, Z0, steps: int, M: int, generator, out: torch.dtype) -> ComposeResult:
    F = fields.F
    matched = Z0.shape[-2] == 1
    Z = Z0.to(fields.dtype)
    ts = _time_grid(steps)
    kept = [] if cfg.keep_states else None
    if M and any(isinstance(s.prior, MixturePrior) for s in fields.streams):
        mu, mask, std = _prior_components_world(fields, fields.dtype)
        scores = _MixtureScores(mu, mask, std, cfg.data_scale, fields.dtype)
    elif M:
        mu, std = _prior_world(fields, fields.dtype)
        scores = _Scores(mu, std, fields.dtype)
    nfe = 0
    w = endpoints = None
    for i in range(steps):
        t = ts[i]
        if M and t < 1.0:
            Z = _corrector(fields, cfg, Z, t, scores, std, generator, out)
            nfe += M
        v, prog, lv = fields.world(Z, t)
        nfe += 1
        last = i == steps - 1
        endpoints = k.euler(Z, v, 1.0 - t) if last or fields.weighting.needs == "endpoints" else None
        _, w = fields.weights(Z, v, t, prog, lv, endpoints)
        Z = k.euler(Z, (w * v).sum(-2, keepdim=True), ts[i + 1] - t)
        if kept is not None:
            kept.append(Z)
    prog_out = None
    if cfg.final_heads or not matched:
        _, prog, lv = fields.world(Z, 1.0, velocity=False)  # at t = 1 only the heads are read
        nfe += 1
        prog_out = None if prog is None else prog.mean(-1)
        if not matched:
            Zo = Z.to(out)
            lv_world = None if lv is None else fields.maps.logvar(lv.to(out), fields.streams)
            _, w = fields.weighting(WeightInputs(progress=None if prog is None else prog.to(out),
                                                 logvar=lv_world, endpoints=Zo), F)
    states = None if kept is None else [Z0] + kept
    if matched:
        return _result(Z[..., 0, :], prog_out, w, endpoints, states, nfe, out)
    return _result(k.weighted_state_mean(Zo, w), prog_out, w, Zo, states, nfe, out)


__all__ = ["FrameMaps", "compose_fused", "supports"]
