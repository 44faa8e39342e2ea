"""Composition of streams trained with the ``mixture`` prior (the paper's "with mixture prior").

Toy streams carry a :class:`MixturePrior`; their fields are exact flow-matching fields of a
Gaussian target from that mixture, per dimension, so the time-t marginal and its score are
known in closed form: component k moves as N((1-t) mu_k + t m, V_t), V_t = (1-t)^2 c^2 + t^2 s.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

import msgbench.geometry as g
from msgbench.compose import ComposeConfig, FieldOut, FrameStream, compose
from msgbench.compose.reference import mixture_scores
from msgbench.compose.streams import MixturePrior, from_stream_model
from tests.test_compose import (
    assert_same_result,
    frame_streams,
    gen,
    random_pose,
    random_streams,
)

D = torch.float64
COMPOSERS = ["ensemble", "flow", "mcmc", "mcmc_matched_steps"]


def as_tangent(z):
    """(..., 8) state -> (..., 7) [pos, Log(q), gripper]."""
    return torch.cat([z[..., :3], g.quat_log(z[..., 3:7]), z[..., 7:]], -1)


def mixture_prior_field(mus, c, m, s):
    """Exact FM field of target N(m, s) (variances s) from the prior sum_k N(mu_k, c^2) / M.

    mus: (M, 7) component means over [x, y, z, rx, ry, rz, gripper]; c: prior std."""
    def field(z, t):
        x = as_tangent(z)[..., None, :]  # (B, K, T, 1, 7)
        V = (1 - t) ** 2 * c**2 + t**2 * s
        d = x - (1 - t) * mus - t * m  # (B, K, T, M, 7)
        r = torch.softmax((-0.5 * d**2 / V).sum(-1, keepdim=True).sum(2, keepdim=True), dim=-2)
        return FieldOut((r * ((m - mus) + (t * s - (1 - t) * c**2) * d / V)).sum(-2))

    return field


def exact_score(x, t, mus, c, m, s):
    """The score of that field's time-t marginal at tangent states x (..., 7)."""
    V = (1 - t) ** 2 * c**2 + t**2 * s
    d = x[..., None, :] - (1 - t) * mus - t * m
    r = torch.softmax((-0.5 * d**2 / V).sum(-1, keepdim=True), dim=-2)
    return (r * (-d / V)).sum(-2)


def toy_prior(mus, c, B=1, T=1):
    """MixturePrior (B, M, T, 8) at the tangent means mus (M, 7), std c in every group."""
    M = len(mus)
    means = torch.cat([mus[:, :3], g.quat_exp(mus[:, 3:6]), mus[:, 6:]], -1)
    return MixturePrior(means[None, :, None].expand(B, M, T, 8).clone(), c, c, c)


def one_component(stream):
    """The same stream with its Gaussian prior written as a one-component mixture."""
    p = stream.prior
    return FrameStream(stream.field, stream.frame, MixturePrior(p.mean[:, None].clone(), p.pos_std, p.rot_std,
                                                                p.grip_std), norm=stream.norm, name=stream.name)


def mixture_streams(seed, Ms=(3, 5), streams=None):
    """random_streams (or ``streams``) with mixture priors of M_f components (different M per stream)."""
    out = []
    gen0 = gen(seed + 100)
    for s, M in zip(streams or random_streams(seed), Ms):
        p = s.prior
        B, T = p.mean.shape[:2]
        off = torch.randn(B, M, 1, 7, generator=gen0, dtype=D) * torch.tensor([1.0] * 3 + [0.5] * 3 + [0.0], dtype=D)
        means = torch.cat([p.mean[:, None, :, :3] + off[..., :3], g.quat_mul(p.mean[:, None, :, 3:7], g.quat_exp(
            off[..., 3:6])), p.mean[:, None, :, 7:].expand(B, M, T, 1)], -1)
        out.append(FrameStream(s.field, s.frame, MixturePrior(means, p.pos_std, p.rot_std, p.grip_std), norm=s.norm))
    return out


# ------------------------------------------------------------------ (a) one component = Gaussian
@pytest.mark.parametrize("composer", COMPOSERS)
@pytest.mark.parametrize("impl", ["fused", "reference"])
@pytest.mark.parametrize("matched", [True, False])
def test_one_component_mixture_equals_the_gaussian_path(composer, impl, matched):
    cfg = ComposeConfig(composer, steps=5, particles=3, mcmc_steps=2, eta=0.05, sample_matching=matched)
    for weighting in ("logvar_2d", "particle_2d"):
        gauss = random_streams(40)
        mix = [one_component(s) for s in gauss]
        a = compose(gauss, weighting, cfg, generator=gen(41), impl=impl)
        b = compose(mix, weighting, cfg, generator=gen(41), impl=impl)
        for x, y in ((a.state, b.state), (a.stream_samples, b.stream_samples), (a.weights, b.weights),
                     (a.progress, b.progress)):
            assert torch.allclose(x, y, atol=1e-12, rtol=0), (x - y).abs().max()
    # and the check can fail: a second component, far away, changes the sample
    two = [FrameStream(s.field, s.frame, dataclasses.replace(s.prior, means=torch.cat(
        [s.prior.means, s.prior.means + 1.0], 1)), norm=s.norm) for s in mix]
    c = compose(two, "particle_2d", cfg, generator=gen(41), impl=impl)
    assert (c.state[..., :3] - b.state[..., :3]).abs().max() > 1e-2


# ------------------------------------------------------------------ sample matching
@pytest.mark.parametrize("impl", ["fused", "reference"])
def test_z0_is_drawn_from_a_component_and_mapped_into_every_frame(impl):
    # Components far apart with a 1e-6 std: every z0 sits on one component's world mean.
    streams = mixture_streams(50, Ms=(4, 2))
    streams = [FrameStream(s.field, s.frame, dataclasses.replace(s.prior, pos_std=1e-6, rot_std=1e-6, grip_std=1e-6),
                           norm=s.norm) for s in streams]
    K = 400
    for matched in (True, False):
        cfg = ComposeConfig("ensemble", steps=1, particles=K, sample_matching=matched, keep_states=True)
        Z0 = compose(streams, "exponential", cfg, generator=gen(51), impl=impl).states[0]  # (B, K, T, F', 8)
        for f in range(Z0.shape[-2]):
            mu, _ = streams[f].prior_components_world()  # (B, 1, T, M, 8)
            gap = (Z0[..., f, None, :3] - mu[..., :3]).norm(dim=-1).amax(2)  # (B, K, M): over the chunk
            hit = gap.argmin(-1)
            assert bool((gap.amin(-1) < 1e-4).all())  # each draw is one component, all T from the same
            M = mu.shape[3]
            freq = torch.stack([(hit == k).double().mean() for k in range(M)])
            assert torch.allclose(freq, torch.full((M,), 1 / M, dtype=D), atol=0.08), freq  # drawn uniformly
        if matched:  # one world z0 for every stream: from stream 0's world image
            assert Z0.shape[-2] == 1


def test_a_stream_models_mixture_prior_has_the_demo_frame_components():
    from msgbench.compose.streams import mixture_prior
    from msgbench.policy.network import NetConfig
    from msgbench.policy.priors import MixtureData, PriorConfig, sample_prior
    from msgbench.policy.stream import StreamConfig, StreamModel
    from msgbench.policy.units import Normalizer
    from msgbench.policy.variance import VarianceTable

    gen0 = gen(60)
    frames = random_pose(gen0, 4)
    center = random_pose(gen0, 1)[0]
    cfg = StreamConfig(horizon=3, net=NetConfig(kind="mlp", hidden=16, layers=1),
                       prior=PriorConfig("mixture", rot_std=1e-7))
    norm = Normalizer((0.1, -0.2, 0.3), 0.25)
    model = StreamModel(cfg, frame="cube", skill=0, task="toy", norm=norm, variance=VarianceTable(torch.zeros(4, 6)),
                        mixture=MixtureData(frames=frames, center=center, pos_std=1e-7))
    prior = mixture_prior(model, 2, D)
    assert prior.means.shape == (2, 4, 3, 8)
    assert (prior.pos_std, prior.rot_std, prior.grip_std) == (1e-7 / 0.25, 1e-7, 1.0)
    ee = random_pose(gen0, 200)
    z = sample_prior(cfg.prior, norm, ee, torch.ones(200, dtype=D), 3, generator=gen(61), mixture=model.mixture)
    gap = (z[:, None, :, :3] - prior.means[0][None, :, :, :3]).norm(dim=-1).amax(-1)  # (200, M)
    assert float(gap.amin(-1).max()) < 1e-5  # every priors.py draw is one of our components
    q_gap = g.quat_angle(z[:, None, :, 3:7], prior.means[0][None, :, :, 3:7]).amax(-1)
    assert float(q_gap.gather(1, gap.argmin(-1, keepdim=True)).max()) < 1e-5
    assert len(gap.argmin(-1).unique()) == 4
    # and the stream adaptor builds it
    stream = from_stream_model(model.double(), frames[:1].expand(2, 7), ee[:2], torch.ones(2, dtype=D))
    assert isinstance(stream.prior, MixturePrior) and torch.equal(stream.prior.means, prior.means)
    model.mixture = None
    with pytest.raises(ValueError, match="needs its MixtureData"):
        from_stream_model(model, frames[:1].expand(2, 7), ee[:2], torch.ones(2, dtype=D))


@pytest.mark.parametrize("composer", ["ensemble", "flow", "mcmc"])
def test_equivariance_under_a_mixture_prior(composer):
    # Moving every frame by A moves the composed sample by A: the components live in the
    # frames, and the responsibilities read frame-invariant distances.
    gen0 = gen(80)
    frames = [random_pose(gen0), random_pose(gen0)]
    A = random_pose(gen0)
    cfg = ComposeConfig(composer, steps=8, particles=4, mcmc_steps=2, eta=0.05)
    w = torch.tensor([0.3, 0.7], dtype=D)
    a = compose(mixture_streams(81, streams=frame_streams(frames)), w, cfg, generator=gen(9))
    b = compose(mixture_streams(81, streams=frame_streams([g.compose(A, f) for f in frames])), w, cfg,
                generator=gen(9))
    moved = g.compose(A[:, None, None], a.state[..., :7])
    assert torch.allclose(b.state[..., :3], moved[..., :3], atol=1e-8)
    assert float(g.quat_angle(b.state[..., 3:7], moved[..., 3:]).max()) < 1e-6
    assert (b.state[..., :3] - a.state[..., :3]).abs().max() > 1e-2


# ------------------------------------------------------------------ (b) the approximate score
MUS = torch.zeros(2, 7, dtype=D)
MUS[0, 0], MUS[1, 0] = -1.0, 1.0  # two components 20 prior stds apart on x
C = 0.1
M1, S1 = torch.tensor([0.5, 0, 0, 0, 0, 0, 0], dtype=D), torch.tensor([0.01] + [0.04] * 6, dtype=D)
M2, S2 = torch.tensor([0.9, 0, 0, 0, 0, 0, 0], dtype=D), torch.tensor([0.04] * 7, dtype=D)


def test_mixture_score_is_exact_early_and_points_to_the_right_mode():
    stream = FrameStream(mixture_prior_field(MUS, C, M1, S1), g.identity_pose(1, dtype=D), toy_prior(MUS, C))
    mu, std = stream.prior_components_world()
    gen0 = gen(70)
    K = 2000
    k = torch.randint(2, (K,), generator=gen0)
    shift = 0.1 * torch.where(torch.rand(K, 1, generator=gen0) < 0.5, -1.0, 1.0).to(D)  # off the mode, both sides
    centre = torch.zeros(1, 1, 1, 1, 8, dtype=D)
    centre[..., 3] = 1.0
    # components this far apart have crisp responsibilities up to t = 0.6: the score is exact
    # there (measured: 1e-14); at t = 0.8 their marginals overlap and it is not (max error 28x)
    for t in (0.0, 0.2, 0.4, 0.6):
        V = (1 - t) ** 2 * C**2 + t**2 * S1
        mode = (1 - t) * MUS[k] + t * M1  # the mean of each sample's component at time t
        x = mode + shift * torch.cat([torch.ones(K, 1), torch.zeros(K, 6)], -1).to(D) + 0.3 * V.sqrt() * torch.randn(
            K, 7, generator=gen0, dtype=D)
        z = torch.cat([x[:, :3], g.quat_exp(x[:, 3:6]), x[:, 6:]], -1)[None, :, None, None]  # (1, K, 1, 1, 8)
        tt = torch.tensor(t, dtype=D)
        v = stream.evaluate(z[..., 0, :], tt).velocity[..., None, :]
        got = mixture_scores(z, v, tt, [mu], std[None])[0, :, 0, 0]
        want = exact_score(x, t, MUS, C, M1, S1)
        err = (got - want).norm(dim=-1) / want.norm(dim=-1)
        assert float(err.max()) < 1e-9, (t, float(err.max()))
        # a corrector step moves x toward its own component's mode, not away
        assert bool((got[:, 0] * (mode[:, 0] - x[:, 0]) > 0).all())
        # the Gaussian score about the components' centre gets it wrong for about half of them
        naive = mixture_scores(z, v, tt, [centre], std[None])[0, :, 0, 0]
        assert float((naive[:, 0] * (mode[:, 0] - x[:, 0]) < 0).double().mean()) > 0.3


def test_mcmc_moves_mixture_prior_samples_toward_the_composed_target():
    # Two streams with one mixture prior and targets N(0.5, 0.01), N(0.9, 0.04) on x; equal
    # weights: the weighted geometric mean has mean 0.58 on x. Measured (K = 2000): flow 0.671,
    # mcmc 0.617 (3 corrector steps), 0.580 (20 steps). The corrector also narrows the samples
    # (std 0.154, 0.062, 0.015; target 0.126): late in the flow, where the components'
    # marginals overlap, the responsibilities flatten towards the prior weights. eta is
    # pinned at 0.03, where these were measured: the test is the corrector, not the default.
    streams = [FrameStream(mixture_prior_field(MUS, C, m, s), g.identity_pose(1, dtype=D), toy_prior(MUS, C))
               for m, s in ((M1, S1), (M2, S2))]
    w = torch.tensor([0.5, 0.5], dtype=D)
    target = float(((M1 / S1 + M2 / S2) / (1 / S1 + 1 / S2))[0])
    out = {}
    for name, kw in (("flow", {"composer": "flow"}), ("mcmc3", {"composer": "mcmc", "mcmc_steps": 3}),
                     ("mcmc20", {"composer": "mcmc", "mcmc_steps": 20})):
        cfg = ComposeConfig(steps=20, particles=2000, final_heads=False, eta=0.03, **kw)
        x = compose(streams, w, cfg, generator=gen(71)).state[0, :, 0]
        assert bool(torch.isfinite(x).all())
        out[name] = abs(float(x[:, 0].mean()) - target)
    assert out["flow"] > 0.06
    assert out["mcmc3"] < 0.7 * out["flow"] and out["mcmc20"] < 0.02, out


# ------------------------------------------------------------------ (d) the two backends agree
@pytest.mark.parametrize("composer", COMPOSERS)
@pytest.mark.parametrize("weighting", ["exponential", "logvar_6d", "particle_2d"])
@pytest.mark.parametrize("matched", [True, False])
def test_backends_compose_alike_on_mixture_priors(composer, weighting, matched):
    # float64 fields: both backends compute in float64 and agree to rounding (1e-9)
    for data_scale in (None, (0.2, 0.1, 0.3)):
        cfg = ComposeConfig(composer, steps=6, particles=4, mcmc_steps=2, eta=0.05, sample_matching=matched,
                            data_scale=data_scale)
        streams = mixture_streams(30)
        a = compose(streams, weighting, cfg, generator=gen(31), impl="fused")
        b = compose(streams, weighting, cfg, generator=gen(31), impl="reference")
        assert_same_result(a, b, atol=1e-9, rot_atol=1e-8)
    c = compose(streams, weighting, cfg, generator=gen(32), impl="fused")
    assert (c.state[..., :3] - b.state[..., :3]).abs().max() > 1e-3


# ------------------------------------------------------------------ (c) MSGPolicy of mixture streams
def _mixture_stream(frame, skill, seed, prior=None):
    """An untrained stream on synthetic samples whose frame poses take 4 values (4 components)."""
    from msgbench.policy.network import NetConfig
    from msgbench.policy.priors import PriorConfig
    from msgbench.policy.stream import StreamConfig
    from msgbench.policy.train import build_stream
    from tests.test_policy_parts import synthetic_samples

    torch.manual_seed(seed)
    samples, *_ = synthetic_samples(n=32, T=16)
    samples.frame = random_pose(gen(seed), 4).repeat(8, 1)
    cfg = StreamConfig(net=NetConfig(kind="mlp", hidden=32, layers=2),
                       prior=prior or PriorConfig("mixture"))
    return build_stream(samples, cfg, frame=frame, skill=skill, task="toy")


def test_skill_streams_must_share_the_mixture_prior():
    from msgbench.compose.policy import MSGPolicy
    from msgbench.policy.priors import PriorConfig

    ee_stream, cube_stream = _mixture_stream("EE", 0, 1), _mixture_stream("cube", 0, 2)
    assert ee_stream.mixture.frames.shape == (4, 7)
    MSGPolicy([[ee_stream, cube_stream]])  # one prior: accepted
    for other in (PriorConfig("pose"), PriorConfig("mixture", rot_std=0.3)):
        with pytest.raises(ValueError, match="different priors or prior scales"):
            MSGPolicy([[ee_stream, _mixture_stream("cube", 0, 2, prior=other)]])


@pytest.mark.slow
@pytest.mark.sim
def test_msg_policy_of_trained_mixture_streams(pick_demos, trained_streams):
    # Tiny streams trained 200 steps with the mixture prior on three real PickCube demos (the
    # session's MLP_MIXTURE set, tests/streams.py); each composer predicts finite unit-quaternion
    # chunks from a demo's start state, and the fused backend agrees with the reference to
    # float32 rounding (1e-5), as on pose-prior streams.
    from msgbench.compose.policy import MSGPolicy
    from tests.streams import MLP_MIXTURE

    skills = trained_streams(MLP_MIXTURE).skills()
    assert all(s.mixture is not None and len(s.mixture.frames) >= 2 for skill in skills for s in skill)
    demo = pick_demos.demos[0]
    ee = torch.as_tensor(demo.ee_pose[:1], dtype=D)
    frames = {"EE": ee.clone(), **{n: torch.as_tensor(p[:1], dtype=D) for n, p in demo.frames.items()}}
    grip = torch.ones(1, dtype=D)
    kw = {"steps": 4, "mcmc_steps": 2}
    for composer in COMPOSERS:
        for k in (0, 1):
            for matched in (True, False):
                cfg = ComposeConfig(composer, weighting="logvar_2d", sample_matching=matched, **kw)
                fused = MSGPolicy(skills, cfg, seed=3)
                a = fused.predict(ee, frames, grip, skill=torch.tensor([k]))
                assert a.poses.shape == (1, 16, 7) and bool(torch.isfinite(a.poses).all())
                assert torch.allclose(a.poses[..., 3:].norm(dim=-1), torch.ones(1, 16, dtype=D), atol=1e-6)
                ref = MSGPolicy(skills, cfg, seed=3, impl="reference")
                b = ref.predict(ee, frames, grip, skill=torch.tensor([k]))
                assert torch.allclose(a.poses[..., :3], b.poses[..., :3], atol=1e-5), (a.poses - b.poses).abs().max()
                assert float(g.quat_angle(a.poses[..., 3:], b.poses[..., 3:]).max()) < 1e-5
    # the chunk starts near the EE (the mixture's world image is around the demos' EE poses)
    flow = MSGPolicy(skills, ComposeConfig("flow", weighting="logvar_2d", **kw), seed=3).predict(
        ee, frames, grip, skill=torch.tensor([0]))
    assert float((flow.poses[0, 0, :3] - ee[0, :3]).norm()) < 0.2
