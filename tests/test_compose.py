"""Composition core against known answers: Gaussian streams in closed form, no training.

Per dimension, for prior N(0, c^2), target N(m, s) (s a variance) and the linear path,
the exact flow-matching field is ``v(x, t) = m + (t s - (1-t) c^2)(x - t m) / V_t``,
``V_t = (1-t)^2 c^2 + t^2 s`` (the brief's formula at c = 1). Rotations use the same
formula on the body rotation vector Log(q) (exact about one axis, small-angle otherwise).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import msgbench.geometry as g
from msgbench.compose import (
    ComposeConfig,
    FieldOut,
    FrameStream,
    GaussianPrior,
    Weighting,
    WeightInputs,
    compose,
    make_weighting,
    particle_weights,
    schedule,
)
from msgbench.policy.units import Normalizer

D = torch.float64


def gaussian_field(m, s, c, *, logvar=None, progress=None):
    """Exact FM field of N(m, s) per velocity dim [x,y,z, rx,ry,rz, g] from prior N(0, c^2)."""
    m, s, c = (torch.as_tensor(a, dtype=D).expand(7) for a in (m, s, c))
    c2 = c**2

    def field(z, t):
        x = torch.cat([z[..., :3], g.quat_log(z[..., 3:7]), z[..., 7:]], dim=-1)
        v = m + (t * s - (1 - t) * c2) * (x - t * m) / ((1 - t) ** 2 * c2 + t**2 * s)
        lv = None if logvar is None else torch.as_tensor(logvar, dtype=D).expand(*z.shape[:-1], -1)
        pr = None if progress is None else torch.full(z.shape[:-1], float(progress), dtype=D)
        return FieldOut(v, pr, lv)

    return field


def prior(B=1, T=1, pos=1.0, rot=1.0, grip=1.0):
    mean = torch.zeros(B, T, 8, dtype=D)
    mean[..., 3] = 1.0
    return GaussianPrior(mean, pos, rot, grip)


def ident(B=1):
    return g.identity_pose(B, dtype=D)


def gen(seed):
    return torch.Generator().manual_seed(seed)


def euclid(x):  # (…, 8) -> (…, 4) position + gripper
    return torch.cat([x[..., :3], x[..., 7:]], -1)


EUC = [0, 1, 2, 6]  # the velocity dims of position and gripper
M1 = torch.tensor([0.5, -1.0, 2.0, 0.0, 0.0, 0.0, 1.0], dtype=D)
S1 = torch.tensor([0.25, 0.5, 0.1, 1.0, 1.0, 1.0, 0.2], dtype=D)
M2 = torch.tensor([-1.0, 0.5, 1.0, 0.0, 0.0, 0.0, -1.0], dtype=D)
S2 = torch.tensor([1.0, 0.1, 0.4, 1.0, 1.0, 1.0, 0.05], dtype=D)


def two_streams(**kw):
    return [FrameStream(gaussian_field(M1, S1, 1.0, **kw), ident(), prior(), name="a"),
            FrameStream(gaussian_field(M2, S2, 1.0, **kw), ident(), prior(), name="b")]


def reference_ode(ms, ss, ws, n=20000):
    """Mean and std at t=1 of dx/dt = sum_f w_f v_f(x, t) from N(0, 1), per dim (numpy, RK4)."""
    ms, ss, ws = (np.asarray(a, dtype=np.float64) for a in (ms, ss, ws))

    def ab(t):  # v = a + b x
        V = (1 - t) ** 2 + t**2 * ss
        k = (t * ss - (1 - t)) / V
        return (ws * (ms - k * t * ms)).sum(0), (ws * k).sum(0)

    mu, sd = np.zeros(ms.shape[1]), np.ones(ms.shape[1])
    h = 1.0 / n
    for i in range(n):
        t = i * h

        def f(t, y):
            a, b = ab(t)
            return np.stack([a + b * y[0], b * y[1]])

        y = np.stack([mu, sd])
        k1 = f(t, y)
        k2 = f(t + h / 2, y + h / 2 * k1)
        k3 = f(t + h / 2, y + h / 2 * k2)
        k4 = f(t + h, y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        mu, sd = y
    return mu, sd


# ------------------------------------------------------------------ Gaussian closed forms
@pytest.mark.parametrize("weights", ["scalar", "precision"])
def test_ensemble_matched_noise_closed_form(weights):
    w = torch.tensor([0.3, 0.7], dtype=D)[:, None].expand(2, 7) if weights == "scalar" else \
        torch.stack([1 / S1, 1 / S2]) / (1 / S1 + 1 / S2)
    res = compose(two_streams(), w, ComposeConfig("ensemble", steps=1000, particles=256, keep_states=True),
                  generator=gen(0))
    z0 = res.states[0][:, :, :, 0]  # (1, K, 1, 8) shared noise
    z0v = torch.cat([z0[..., :3], z0[..., 7:]], -1)
    wv = w[:, EUC]
    expect = wv[0] * (M1[EUC] + S1[EUC].sqrt() * z0v) + wv[1] * (M2[EUC] + S2[EUC].sqrt() * z0v)
    got = euclid(res.state)
    assert torch.allclose(got, expect, atol=5e-3), (got - expect).abs().max()
    # per-sample equality implies the std is exactly sum_f w_f sqrt(s_f) times the noise's
    ratio = got.std(1) / z0v.std(1)
    assert torch.allclose(ratio.squeeze(), (wv[0] * S1[EUC].sqrt() + wv[1] * S2[EUC].sqrt()), atol=5e-3)
    if weights == "precision":  # its mean is the product mean
        prod_mean = (M1 / S1 + M2 / S2) / (1 / S1 + 1 / S2)
        assert torch.allclose(got.mean(1).squeeze() - (wv * torch.stack([S1, S2])[:, EUC].sqrt()).sum(0)
                              * z0v.mean(1).squeeze(), prod_mean[EUC], atol=5e-3)


def test_ensemble_logvar_weights_are_precision_weights():
    streams = [FrameStream(gaussian_field(M1, S1, 1.0, logvar=S1[:6].log()), ident(), prior()),
               FrameStream(gaussian_field(M2, S2, 1.0, logvar=S2[:6].log()), ident(), prior())]
    res = compose(streams, "logvar_6d", ComposeConfig("ensemble", steps=50, particles=4), generator=gen(1))
    w = res.weights[0, 0, 0]  # (F, 7)
    expect = (1 / S1[:6]) / (1 / S1[:6] + 1 / S2[:6])
    assert torch.allclose(w[0, :6], expect, atol=1e-10)
    assert torch.allclose(w.sum(0), torch.ones(7, dtype=D), atol=1e-12)


def test_flow_composition_matches_reference_ode():
    w = torch.tensor([0.35, 0.65], dtype=D)
    res = compose(two_streams(), w, ComposeConfig("flow", steps=400, particles=256, keep_states=True),
                  generator=gen(2))
    mu, sd = reference_ode(torch.stack([M1, M2])[:, EUC], torch.stack([S1, S2])[:, EUC], w[:, None])
    z0 = res.states[0][:, :, :, 0]
    z0v = torch.cat([z0[..., :3], z0[..., 7:]], -1)
    expect = torch.as_tensor(mu) + torch.as_tensor(sd) * z0v  # the flow map is affine in z0
    assert torch.allclose(euclid(res.state), expect, atol=1e-2), (euclid(res.state) - expect).abs().max()
    # and it is not the ensemble's answer (the test can tell them apart)
    ens = w[0] * S1[EUC].sqrt() + w[1] * S2[EUC].sqrt()
    assert (torch.as_tensor(sd) - ens).abs().max() > 0.03


def test_mcmc_approaches_weighted_geometric_mean():
    w = torch.tensor([0.5, 0.5], dtype=D)
    # eta small: the unadjusted Langevin step inflates the variance by 1 / (1 - h P / 2)
    cfg = ComposeConfig("mcmc", steps=20, particles=1000, mcmc_steps=20, eta=0.01, final_heads=False)
    res = compose(two_streams(), w, cfg, generator=gen(3))
    prec = w[0] / S1 + w[1] / S2
    mean = (w[0] * M1 / S1 + w[1] * M2 / S2) / prec
    std = prec.rsqrt()
    got = euclid(res.state)[0, :, 0]  # (K, 4)
    assert torch.allclose(got.mean(0), mean[EUC], atol=0.1), (got.mean(0), mean[EUC])
    assert torch.allclose(got.std(0), std[EUC], rtol=0.06), (got.std(0), std[EUC])
    flow = euclid(compose(two_streams(), w, ComposeConfig("flow", steps=20, particles=1000),
                          generator=gen(3)).state)[0, :, 0]
    err_mcmc = (got.std(0) - std[EUC]).abs().sum() + (got.mean(0) - mean[EUC]).abs().sum()
    err_flow = (flow.std(0) - std[EUC]).abs().sum() + (flow.mean(0) - mean[EUC]).abs().sum()
    assert err_mcmc < 0.5 * err_flow


def test_mcmc_matched_steps_is_plain_flow_with_more_steps():
    w = torch.tensor([0.4, 0.6], dtype=D)
    a = compose(two_streams(), w, ComposeConfig("mcmc_matched_steps", steps=5, mcmc_steps=3, particles=3),
                generator=gen(4))
    b = compose(two_streams(), w, ComposeConfig("flow", steps=20, particles=3), generator=gen(4))
    m = compose(two_streams(), w, ComposeConfig("mcmc", steps=5, mcmc_steps=3, particles=3), generator=gen(4))
    assert torch.equal(a.state, b.state)
    assert a.nfe == m.nfe == 21  # 5 * (3 + 1) + the final heads


def test_without_sample_matching():
    w = torch.tensor([0.5, 0.5], dtype=D)
    # flow: one state per stream, moved by the same composed velocity; output their weighted mean
    res = compose(two_streams(), w, ComposeConfig("flow", steps=20, particles=8, sample_matching=False,
                                                  keep_states=True), generator=gen(5))
    Z0, Z1 = res.states[0], res.states[-1]
    assert Z0.shape[-2] == 2 and not torch.allclose(Z0[..., 0, :], Z0[..., 1, :])
    shift = euclid(Z1 - Z0)
    assert torch.allclose(shift[..., 0, :], shift[..., 1, :], atol=1e-12)
    assert torch.allclose(euclid(res.state), euclid(Z1).mean(-2), atol=1e-12)
    # ensemble: each stream from its own noise, so it differs from the matched one
    a = compose(two_streams(), w, ComposeConfig("ensemble", steps=20, particles=8), generator=gen(5))
    b = compose(two_streams(), w, ComposeConfig("ensemble", steps=20, particles=8, sample_matching=False),
                generator=gen(5))
    assert not torch.allclose(a.state, b.state)


# ------------------------------------------------------------------ weights
def test_schedules_follow_design():
    p = torch.tensor([0.0, 0.2, 0.5, 0.7, 1.0], dtype=D)
    f = {"constant": torch.full_like(p, 0.5), "threshold": (p < 0.5).to(D), "linear": 1 - p,
         "exponential": (1 - p) ** 4, "linear_as_printed": p}
    for name, src in f.items():
        w2 = schedule(name, p, 2)[..., 0]
        assert torch.allclose(w2[:, 0], src) and torch.allclose(w2[:, 1], 1 - src)
        w3 = schedule(name, p, 3)[..., 0]
        assert torch.allclose(w3[:, 0], src)
        assert torch.allclose(w3[:, 1], (1 - src) / 2) and torch.allclose(w3[:, 2], (1 - src) / 2)
        assert torch.allclose(w3.sum(-1), torch.ones_like(p))
    # the composed progress is the unweighted mean over streams
    prog = torch.tensor([[0.2, 0.6]], dtype=D)
    w, _ = make_weighting("linear")(WeightInputs(progress=prog), 2)
    assert torch.allclose(w[0, :, 0], torch.tensor([0.6, 0.4], dtype=D))


def test_logvar_weights_sum_to_one_and_favour_low_variance():
    lv = torch.log(torch.tensor([[0.01, 0.02, 0.03, 0.1, 0.2, 0.3], [0.04, 0.01, 0.03, 0.05, 0.4, 0.3]],
                                dtype=D))
    w, _ = Weighting("logvar_6d")(WeightInputs(logvar=lv), 2)
    assert torch.allclose(w.sum(0), torch.ones(7, dtype=D))
    assert torch.allclose(w[0, :6], (1 / lv[0].exp()) / (1 / lv.exp()).sum(0))
    assert w[0, 0] > 0.5 and w[1, 1] > 0.5 and abs(w[0, 2] - 0.5) < 1e-12
    w2, _ = Weighting("logvar_2d")(WeightInputs(logvar=lv[:, [0, 3]]), 2)
    assert torch.allclose(w2[:, 0], torch.tensor([0.8, 0.2], dtype=D)) and torch.allclose(w2[:, 3], w2[:, 4])
    assert torch.allclose(w2[:, 6], w2[:, 0])  # the gripper follows position
    raw, vel = Weighting("logvar_6d", normalise=False)(WeightInputs(logvar=lv), 2)
    assert torch.allclose(raw[:, :6], 1 / lv.exp()) and torch.allclose(vel[:, :6], w[:, :6])


def test_logvar_6d_is_mapped_to_world():
    rot = g.make_pose(torch.zeros(1, 3, dtype=D), g.quat_exp(torch.tensor([[0, 0, math.pi / 2]], dtype=D)))
    s = FrameStream(gaussian_field(M1, S1, 1.0, logvar=torch.log(torch.tensor([1.0, 4.0, 9, 1, 1, 1], dtype=D))),
                    rot, prior(), norm=Normalizer((0.0, 0.0, 0.0), 2.0))
    z = s.sample_prior_world(1, gen(0))
    lv = s.evaluate(z, torch.tensor(0.5, dtype=D)).logvar[0, 0, 0]
    # 90 deg about z swaps x and y; alpha = 2 multiplies the position variances by 4
    assert torch.allclose(lv.exp(), torch.tensor([16.0, 4.0, 36.0, 1, 1, 1], dtype=D), atol=1e-9)


def test_particle_weights_sum_to_one_and_favour_low_variance():
    gen0 = gen(6)
    K = 64
    q = g.quat_exp(0.05 * torch.randn(1, K, 1, 2, 3, generator=gen0, dtype=D))
    pos = torch.randn(1, K, 1, 2, 3, generator=gen0, dtype=D) * torch.tensor([[0.1], [0.5]], dtype=D)
    q = q.clone()
    q[..., 1, :] = g.quat_exp(0.3 * torch.randn(1, K, 1, 3, generator=gen0, dtype=D))
    grip = torch.zeros(1, K, 1, 2, 1, dtype=D)
    ends = torch.cat([pos, q, grip], -1)
    for dims in (6, 2):
        w = particle_weights(ends, dims)
        assert w.shape == (1, 1, 1, 2, dims)
        assert torch.allclose(w.sum(-2), torch.ones_like(w.sum(-2)))
        assert bool((w[..., 0, :] > 0.8).all())  # stream 0 has 5x smaller std in every dim
    # through a composer: the particle variance of the one-step endpoints
    streams = [FrameStream(gaussian_field(M1, 0.01, 1.0), ident(), prior()),
               FrameStream(gaussian_field(M2, 1.0, 1.0), ident(), prior())]
    res = compose(streams, "particle_2d", ComposeConfig("flow", steps=10, particles=32), generator=gen(7))
    assert torch.allclose(res.weights.sum(-2), torch.ones_like(res.weights.sum(-2)))
    assert bool((res.weights[..., 0, :] > 0.6).all())


# ------------------------------------------------------------------ equivariance
def random_pose(gen0, B=1):
    return g.make_pose(torch.randn(B, 3, generator=gen0, dtype=D),
                       g.quat_exp(torch.randn(B, 3, generator=gen0, dtype=D)))


def frame_streams(frames, *, lv2=False):
    ms = [torch.tensor([0.3, -0.2, 0.5, 0.2, -0.1, 0.3, 0.8], dtype=D),
          torch.tensor([-0.4, 0.1, 0.2, -0.3, 0.2, 0.1, -0.5], dtype=D)]
    ss = [torch.tensor([0.04, 0.09, 0.02, 0.01, 0.04, 0.02, 0.1], dtype=D),
          torch.tensor([0.02, 0.01, 0.08, 0.03, 0.01, 0.05, 0.2], dtype=D)]
    norms = [Normalizer((0.1, 0.0, -0.2), 0.5), Normalizer((0.0, 0.3, 0.1), 2.0)]
    out = []
    for f in range(2):
        lv = torch.log(torch.stack([ss[f][:3].mean(), ss[f][3:6].mean()])) if lv2 else None
        field = gaussian_field(ms[f], ss[f], torch.tensor([0.5] * 3 + [0.3] * 3 + [0.5], dtype=D), logvar=lv)
        out.append(FrameStream(field, frames[f], prior(pos=0.5, rot=0.3, grip=0.5), norm=norms[f]))
    return out


@pytest.mark.parametrize("composer", ["ensemble", "flow", "mcmc"])
@pytest.mark.parametrize("weights", ["scalar", "2d", "logvar_2d", "particle_2d"])
def test_equivariance(composer, weights):
    gen0 = gen(8)
    frames = [random_pose(gen0), random_pose(gen0)]
    A = random_pose(gen0)
    w = {"scalar": torch.tensor([0.3, 0.7], dtype=D),
         "2d": torch.tensor([[0.2, 0.6], [0.8, 0.4]], dtype=D)}.get(weights, weights)
    cfg = ComposeConfig(composer, steps=8, particles=4, mcmc_steps=2, eta=0.05)
    a = compose(frame_streams(frames, lv2=weights == "logvar_2d"), w, cfg, generator=gen(9))
    b = compose(frame_streams([g.compose(A, f) for f in frames], lv2=weights == "logvar_2d"), w, cfg,
                generator=gen(9))
    moved = g.compose(A[:, None, None], a.state[..., :7])
    assert torch.allclose(b.state[..., :3], moved[..., :3], atol=1e-8)
    assert torch.allclose(g.quat_angle(b.state[..., 3:7], moved[..., 3:]), torch.zeros(1, dtype=D), atol=1e-6)
    assert torch.allclose(b.state[..., 7:], a.state[..., 7:], atol=1e-8)
    # and the output does depend on the frames (the check can fail)
    assert (b.state[..., :3] - a.state[..., :3]).abs().max() > 1e-2


# ------------------------------------------------------------------ MCMC on S^3
def test_mcmc_on_s3_moves_toward_target():
    """Rotation-only streams: about z, targets N(0.4, 0.01) and N(0.8, 0.09) rad^2, equal
    weights; about x and y both N(0, 0.01); prior Exp(N(0, 0.3^2 I)).

    The weighted geometric mean about z is N(0.4444, 0.018): std 0.134 rad.
    """
    c = torch.tensor([1.0, 1, 1, 0.3, 0.3, 0.3, 1], dtype=D)
    def mk(mz, sz):
        return gaussian_field(torch.tensor([0, 0, 0, 0, 0, mz, 0], dtype=D),
                              torch.tensor([1, 1, 1, 0.01, 0.01, sz, 1], dtype=D), c)
    streams = [FrameStream(mk(0.4, 0.01), ident(), prior(rot=0.3)),
               FrameStream(mk(0.8, 0.09), ident(), prior(rot=0.3))]
    w = torch.tensor([0.5, 0.5], dtype=D)
    prec = 0.5 / 0.01 + 0.5 / 0.09
    mean, std = (0.5 * 0.4 / 0.01 + 0.5 * 0.8 / 0.09) / prec, prec ** -0.5

    def angle_stats(composer, **kw):
        res = compose(streams, w, ComposeConfig(composer, steps=20, particles=1000, final_heads=False, **kw),
                      generator=gen(10))
        rz = g.quat_log(res.state[0, :, 0, 3:7])
        assert rz[:, :2].mean(0).abs().max() < 0.02 and rz[:, :2].std(0).max() < 0.13
        return float(rz[:, 2].mean()), float(rz[:, 2].std())

    fm, fs = angle_stats("flow")
    mm, ms = angle_stats("mcmc", mcmc_steps=10, eta=0.2, data_scale=(1.0, 0.1, 1.0))
    assert abs(mm - mean) < 0.03 and abs(ms - std) / std < 0.1, (mm, ms, mean, std)
    assert abs(mm - mean) + abs(ms - std) < 0.5 * (abs(fm - mean) + abs(fs - std)), (fm, fs, mm, ms)


# ------------------------------------------------------------------ errors
def test_unknown_names_are_clear_errors():
    with pytest.raises(ValueError, match="unknown composer 'bogus'; allowed: ensemble, flow, mcmc"):
        ComposeConfig("bogus")
    with pytest.raises(ValueError, match="unknown weighting 'bogus'; allowed: constant, threshold"):
        make_weighting("bogus")
    with pytest.raises(ValueError, match="unknown schedule 'logvar_6d'"):
        schedule("logvar_6d", torch.zeros(1), 2)
    with pytest.raises(ValueError, match="F >= 2"):
        compose(two_streams()[:1], "constant", ComposeConfig("flow"))
    with pytest.raises(ValueError, match="needs logvar"):
        compose(two_streams(), "logvar_2d", ComposeConfig("flow", steps=2), generator=gen(0))


# ------------------------------------------------------------------ real StreamModel adaptor
def test_stream_model_adaptor_matches_its_own_sampler():
    from msgbench.compose import from_stream_model
    from msgbench.policy.network import NetConfig
    from msgbench.policy.stream import StreamConfig, StreamModel
    from msgbench.policy.variance import VarianceTable

    torch.manual_seed(0)
    cfg = StreamConfig(horizon=4, net=NetConfig(kind="mlp", hidden=32, layers=2), logvar_dims=2)
    models = [StreamModel(cfg, frame=f, skill=0, task="toy", norm=Normalizer((0.1, 0.0, 0.2), a),
                          variance=VarianceTable(torch.zeros(4, 6))).double() for f, a in (("ee", 0.1), ("cube", 0.3))]
    gen0 = gen(11)
    B = 2
    ee = random_pose(gen0, B)
    frames = [random_pose(gen0, B), random_pose(gen0, B)]
    grip = torch.ones(B, dtype=D)
    streams = [from_stream_model(m, f, g.to_local(ee, f), grip) for m, f in zip(models, frames)]
    res = compose(streams, torch.tensor([1.0, 0.0], dtype=D), ComposeConfig("ensemble", steps=5, keep_states=True),
                  generator=gen(12))
    z0_model = streams[0].to_model(res.states[0][..., 0, :])[:, 0]  # (B, T, 8)
    with torch.no_grad():
        z1, _ = models[0].sample(g.to_local(ee, frames[0]), grip, steps=5, z0=z0_model)
    local, gr = models[0].to_local_poses(z1)
    world = g.to_world(local, frames[0][:, None])
    assert torch.allclose(res.state[:, 0, :, :3], world[..., :3], atol=1e-9)
    assert torch.allclose(g.quat_angle(res.state[:, 0, :, 3:7], world[..., 3:]), torch.zeros(1, dtype=D),
                          atol=1e-6)
    assert torch.allclose(res.state[:, 0, :, 7], gr, atol=1e-9)
    # every composer x a few weightings run on real streams with K particles
    for composer in ("ensemble", "flow", "mcmc"):
        for weighting in ("exponential", "logvar_2d", "particle_2d"):
            with torch.no_grad():
                out = compose(streams, weighting, ComposeConfig(composer, steps=3, particles=4, mcmc_steps=1),
                              generator=gen(13))
            assert out.state.shape == (B, 4, 4, 8) and bool(torch.isfinite(out.state).all())
            assert out.progress.shape == (B, 4, 4)
            assert torch.allclose(out.weights.sum(-2), torch.ones_like(out.weights.sum(-2)))


def mixture_field(means, variances, weights):
    """Exact FM field, per dimension, of a Gaussian mixture from prior N(0, 1):
    the responsibility-weighted mix of each component's Gaussian field."""
    comps = [(torch.as_tensor(m, dtype=D), torch.as_tensor(s, dtype=D), float(w))
             for m, s, w in zip(means, variances, weights)]

    def field(z, t):
        x = torch.cat([z[..., :3], g.quat_log(z[..., 3:7]), z[..., 7:]], dim=-1)
        logits, vs = [], []
        for m, s, w in comps:
            var = (1 - t) ** 2 + t**2 * s
            logits.append(math.log(w) - 0.5 * ((x - t * m) ** 2 / var + torch.log(var)))
            vs.append(m + (t * s - (1 - t)) * (x - t * m) / var)
        r = torch.softmax(torch.stack(logits), dim=0)
        return FieldOut((r * torch.stack(vs)).sum(0), None, None)

    return field


def test_flow_composition_finds_a_common_mode_where_the_ensemble_does_not():
    # The paper's Fig. 4 toy, on the x axis: stream A is bimodal at +-1, stream B unimodal at 0.8.
    mA = torch.zeros(7, dtype=D)
    mA[0] = 1.0
    bimodal = mixture_field([mA, -mA], [torch.full((7,), 0.01, dtype=D)] * 2, [0.5, 0.5])
    mB = torch.zeros(7, dtype=D)
    mB[0] = 0.8
    unimodal = gaussian_field(mB, torch.full((7,), 0.09, dtype=D), 1.0)
    streams = [FrameStream(bimodal, ident(), prior(), name="bimodal"),
               FrameStream(unimodal, ident(), prior(), name="unimodal")]
    cfgs = {"ensemble": ComposeConfig("ensemble", steps=100, particles=2000, final_heads=False),
            "flow": ComposeConfig("flow", steps=100, particles=2000, final_heads=False),
            "mcmc": ComposeConfig("mcmc", steps=50, particles=2000, mcmc_steps=5, eta=0.5, data_scale=(0.1, 1.0, 1.0),
                                  final_heads=False)}
    w = torch.tensor([0.5, 0.5], dtype=D)
    out = {c: compose(streams, w, cfg, generator=gen(0)).state[0, :, 0, 0] for c, cfg in cfgs.items()}
    near = {c: float(((x - 0.9).abs() < 0.3).double().mean()) for c, x in out.items()}
    # measured: ensemble 0.44, flow 0.66, mcmc 0.89 (c = 0.1 keeps h x precision small
    # near t = 1, where A's modes have precision 100: the corrector is stable)
    # the ensemble sends the z0 < 0 half to -1 in A, averages it with B, and lands between the modes
    assert near["ensemble"] < 0.6
    # flow composition pulls samples to the shared mode (+1 of A, 0.8 of B); MCMC reinforces it
    assert near["flow"] > near["ensemble"] + 0.1
    assert near["mcmc"] > near["flow"]


# ------------------------------------------------------------------ the two backends agree
def test_kernels_match_geometry():
    from msgbench.compose import kernels as k
    from msgbench.compose.mean import weighted_state_mean
    from msgbench.policy.flow import euler_step

    gen0 = gen(20)
    w = 2.0 * torch.randn(200, 3, generator=gen0, dtype=D)
    w[:5] *= 1e-9  # tiny angles
    w[5] = 0.0
    w[6:12] *= (math.pi - 1e-6) / w[6:12].norm(dim=-1, keepdim=True)  # near pi
    q, p = g.quat_exp(w), g.quat_exp(torch.randn(200, 3, generator=gen0, dtype=D))
    q[::3] = -q[::3]  # both hemispheres
    # the kernels are plain float64 arithmetic: equal to roma's results to rounding
    assert torch.allclose(k.quat_exp(w), g.quat_exp(w), atol=1e-14)
    assert torch.allclose(k.quat_mul(q, p), g.quat_mul(q, p), atol=1e-14)
    assert torch.allclose(k.quat_log(q), g.quat_log(q), atol=1e-12)
    assert torch.allclose((k.left_matrix(q) @ p[..., None])[..., 0], g.quat_mul(q, p), atol=1e-14)
    a, b = random_pose(gen0, 200), random_pose(gen0, 200)
    assert torch.allclose(k.to_local(a, b), g.to_local(a, b), atol=1e-14)
    z = torch.cat([a, torch.randn(200, 1, generator=gen0, dtype=D)], -1)
    v = torch.randn(200, 7, generator=gen0, dtype=D)
    assert torch.allclose(k.euler(z, v, 0.3), euler_step(z, v, 0.3), atol=1e-14)
    # per-dimension weighted means over F = 3 states, rotations spread up to ~pi
    states = torch.cat([random_pose(gen0, 40 * 3).reshape(40, 3, 7),
                        torch.randn(40, 3, 1, generator=gen0, dtype=D)], -1)
    wts = torch.rand(40, 3, 7, generator=gen0, dtype=D)
    ref, got = weighted_state_mean(states, wts), weighted_state_mean(states, wts, quat=k)
    assert torch.allclose(got[..., [0, 1, 2, 7]], ref[..., [0, 1, 2, 7]], atol=1e-12)
    assert float(g.quat_angle(got[..., 3:7], ref[..., 3:7]).max()) < 1e-8


def varying_field(m, s, c, lv, gen0):
    """A Gaussian field whose progress and 6D logvar heads vary with the state, so that
    schedule and logvar weights change along the flow."""
    base = gaussian_field(m, s, c)
    a = 0.5 * torch.randn(8, generator=gen0, dtype=D)

    def field(z, t):
        out = base(z, t)
        prog = torch.sigmoid(z @ a.to(z.dtype) + 2 * t - 1)
        return FieldOut(out.velocity, prog, lv + 0.3 * torch.tanh(z[..., :6]))

    return field


def random_streams(seed, B=2, F=2):
    gen0 = gen(seed)
    out = []
    for f in range(F):
        m = 0.3 * torch.randn(7, generator=gen0, dtype=D)
        s = 0.01 + 0.1 * torch.rand(7, generator=gen0, dtype=D)
        lv = torch.randn(6, generator=gen0, dtype=D)
        shift = tuple((0.1 * torch.randn(3, generator=gen0)).tolist())
        norm = Normalizer(shift, 0.3 + float(torch.rand(1, generator=gen0)))
        field = varying_field(m, s, torch.tensor([0.5] * 3 + [0.3] * 3 + [0.5], dtype=D), lv, gen0)
        out.append(FrameStream(field, random_pose(gen0, B), prior(B=B, T=3, pos=0.5, rot=0.3, grip=0.5), norm=norm))
    return out


def assert_same_result(a, b, *, atol, rot_atol):
    assert a.nfe == b.nfe
    for x, y in ((a.state, b.state), (a.stream_samples, b.stream_samples)):
        assert x.shape == y.shape and x.dtype == y.dtype
        assert torch.allclose(x[..., [0, 1, 2, 7]], y[..., [0, 1, 2, 7]], atol=atol), (x - y).abs().max()
        assert float(g.quat_angle(x[..., 3:7], y[..., 3:7]).max()) < rot_atol
    assert torch.allclose(a.weights.expand_as(b.weights), b.weights, atol=atol)
    assert (a.progress is None) == (b.progress is None)
    if a.progress is not None:
        assert torch.allclose(a.progress, b.progress, atol=atol)


WEIGHTINGS_UNDER_TEST = ["exponential", "linear", "logvar_6d", "logvar_2d", "particle_2d", "particle_6d", "fixed"]


def test_backend_operations_agree():
    # Each operation of the backend protocol, fused (batched maps, kernels) against the
    # reference (per stream, msgbench.geometry), float64: equal to rounding (1e-12).
    from msgbench.compose import kernels as k
    from msgbench.compose.fused import FusedBackend
    from msgbench.compose.reference import ReferenceBackend

    streams = random_streams(33, B=2, F=3)
    fused, ref = FusedBackend(streams), ReferenceBackend(streams)
    gen0 = gen(34)
    Z = torch.cat([random_pose(gen0, 2 * 4 * 3 * 3).reshape(2, 4, 3, 3, 7), torch.randn(2, 4, 3, 3, 1, generator=gen0,
                                                                                      dtype=D)], -1)
    v = torch.randn(2, 4, 3, 3, 7, generator=gen0, dtype=D)
    for L in (6, 2):
        lv = torch.randn(2, 4, 3, 3, L, generator=gen0, dtype=D)
        assert torch.allclose(fused.logvar_to_world(lv), ref.logvar_to_world(lv), atol=1e-12)
    for shared in (Z[..., :1, :], Z):  # one state read by every stream, or one each
        for a, b in ((fused.to_model(shared), ref.to_model(shared)), (fused.to_world(shared), ref.to_world(shared))):
            assert torch.allclose(a[..., [0, 1, 2, 7]], b[..., [0, 1, 2, 7]], atol=1e-12)
            assert float(g.quat_angle(a[..., 3:7], b[..., 3:7]).max()) < 1e-9
        assert torch.allclose(ref.to_world(ref.to_model(shared))[..., :3], shared[..., :3].expand_as(Z[..., :3]),
                              atol=1e-12)
    assert torch.allclose(fused.velocity_to_world(v), ref.velocity_to_world(v), atol=1e-12)
    assert torch.allclose(fused.euler(Z, v, 0.3), ref.euler(Z, v, 0.3), atol=1e-12)
    scale = torch.rand(7, generator=gen0, dtype=D)
    eps = torch.randn(2, 4, 3, 1, 7, generator=gen0, dtype=D)
    assert torch.allclose(fused.source_noise(scale)(eps), ref.source_noise(scale)(eps), atol=1e-12)
    q = Z[..., 3:7]
    assert torch.allclose(fused.fixed_left(k.quat_conj(q))(q.flip(1)), ref.fixed_left(g.quat_conj(q))(q.flip(1)),
                          atol=1e-12)
    assert fused.quat is k and ref.quat is g.quaternion


@pytest.mark.parametrize("composer", ["ensemble", "flow", "mcmc", "mcmc_matched_steps"])
@pytest.mark.parametrize("weighting", WEIGHTINGS_UNDER_TEST)
@pytest.mark.parametrize("matched", [True, False])
def test_backends_compose_alike(composer, weighting, matched):
    # float64 fields: both backends compute in float64, so they agree to rounding (1e-9)
    w = torch.tensor([[0.2, 0.7], [0.8, 0.3]], dtype=D) if weighting == "fixed" else weighting
    cfg = ComposeConfig(composer, steps=6, particles=4, mcmc_steps=2, eta=0.05, sample_matching=matched,
                        keep_states=True)
    streams = random_streams(30)
    a = compose(streams, w, cfg, generator=gen(31), impl="fused")
    b = compose(streams, w, cfg, generator=gen(31), impl="reference")
    assert_same_result(a, b, atol=1e-9, rot_atol=1e-8)
    assert len(a.states) == len(b.states)
    for x, y in zip(a.states, b.states):
        assert torch.allclose(x[..., :3], y[..., :3], atol=1e-9)
    # and the comparison can fail: another seed gives another sample
    c = compose(streams, w, cfg, generator=gen(32), impl="fused")
    assert (c.state[..., :3] - b.state[..., :3]).abs().max() > 1e-3


@pytest.mark.parametrize("impl", ["fused", "reference"])
def test_ensemble_mean_across_pi(impl):
    # Two streams whose samples turn +170 and -170 deg about z (20 deg apart across pi, the
    # second on the other quaternion hemisphere): weights 0.75 / 0.25 give 175 deg, not 5 deg.
    def turn(deg, sign):
        q = g.quat_exp(torch.tensor([0.0, 0.0, math.radians(deg)], dtype=D))
        return FrameStream(lambda z, t: FieldOut(torch.zeros(*z.shape[:-1], 7, dtype=D)), ident(),
                           GaussianPrior(torch.cat([torch.zeros(3, dtype=D), sign * q, torch.zeros(1, dtype=D)])
                                         .expand(1, 1, 8), 1e-9, 1e-9, 1e-9))
    streams = [turn(170, 1.0), turn(-170, -1.0)]
    # zero fields and a 1e-9 prior: each stream's sample is its prior mean, so only the mean acts;
    # sample matching off so that each stream starts from its own prior
    res = compose(streams, torch.tensor([0.75, 0.25], dtype=D),
                  ComposeConfig("ensemble", steps=1, sample_matching=False), generator=gen(0), impl=impl)
    expect = g.quat_exp(torch.tensor([0.0, 0.0, math.radians(175)], dtype=D))
    assert float(g.quat_angle(res.state[0, 0, 0, 3:7], expect)) < 1e-6
