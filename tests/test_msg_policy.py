"""MSGPolicy: composition of trained streams behind the rollout interface; swap without retraining."""

import json

import pytest
import torch

import msgbench.geometry as g
from msgbench.compose.config import ComposeConfig
from msgbench.compose.policy import MSGPolicy
from msgbench.policy.flow import STEPS
from msgbench.policy.network import NetConfig
from msgbench.policy.priors import PriorConfig
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import build_stream
from tests.test_policy_parts import synthetic_samples

DT = torch.float64
CFG = StreamConfig(net=NetConfig(kind="mlp", hidden=64, layers=2))


def _stream(frame, skill, cfg=CFG, seed=0):
    torch.manual_seed(seed)
    samples, *_ = synthetic_samples(n=32, T=cfg.horizon)
    return build_stream(samples, cfg, frame=frame, skill=skill, task="toy")


def _frames():
    cube = g.make_pose(torch.tensor([[0.1, 0.05, 0.02]], dtype=DT),
                       g.quat_exp(torch.tensor([[0.0, 0.0, 0.7]], dtype=DT)))
    goal = g.make_pose(torch.tensor([[-0.1, 0.1, 0.2]], dtype=DT), g.identity_pose(1, dtype=DT)[:, 3:])
    ee = g.make_pose(torch.tensor([[0.0, 0.0, 0.3]], dtype=DT), torch.tensor([[0.0, 1.0, 0.0, 0.0]], dtype=DT))
    return ee, {"EE": ee.clone(), "cube": cube, "goal": goal}


def test_every_composer_predicts_a_valid_chunk_from_the_same_streams():
    skills = [[_stream("EE", 0), _stream("cube", 0, seed=1)], [_stream("cube", 1, seed=2), _stream("goal", 1, seed=3)]]
    ee, frames = _frames()
    base = MSGPolicy(skills, ComposeConfig("ensemble", weighting="exponential"))
    for composer, weighting in [("ensemble", "exponential"), ("flow", "linear"), ("mcmc", "logvar_2d"),
                                ("flow", "particle_2d"), ("mcmc_matched_steps", "constant")]:
        policy = base.with_composition(composer=composer, weighting=weighting,
                                       particles=4 if "particle" in weighting else 1)
        assert all(a is b for sa, sb in zip(policy.skills, skills) for a, b in zip(sa, sb))  # no retraining
        for k in (0, 1):
            chunk = policy.predict(ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([k]))
            assert chunk.poses.shape == (1, 16, 7) and torch.isfinite(chunk.poses).all()
            assert torch.allclose(chunk.poses[..., 3:].norm(dim=-1), torch.ones(1, 16, dtype=DT), atol=1e-6)
            assert set(chunk.gripper.unique().tolist()) <= {-1.0, 1.0}
            d = chunk.diagnostics
            assert d.weights.shape == (1, 2, 7) and d.stream_samples.shape == (1, 2, 16, 7)
            w = d.weights_chunk
            assert torch.allclose(w.sum(1), torch.ones_like(w.sum(1)), atol=1e-6)  # normalised per dim
            if policy.cfg.particles > 1:
                assert d.particles.shape == (1, 2, 4, 16, 7)


def test_reset_makes_predictions_reproducible_and_composer_changes_the_output():
    skills = [[_stream("EE", 0), _stream("cube", 0, seed=1)]]
    ee, frames = _frames()
    policy = MSGPolicy(skills, ComposeConfig("flow", weighting="exponential"), seed=3)
    a = policy.predict(ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([0])).poses
    policy.reset()
    b = policy.predict(ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([0])).poses
    assert torch.equal(a, b)
    ensemble = policy.with_composition(composer="ensemble")
    c = ensemble.predict(ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([0])).poses
    assert not torch.allclose(a, c)


def test_streams_from_other_skills_or_priors_are_rejected():
    with pytest.raises(ValueError, match="belongs to skill 1, not to skill 0"):
        MSGPolicy([[_stream("EE", 0), _stream("cube", 1)]])
    other = StreamConfig(net=CFG.net, prior=PriorConfig("pose", pos_std=0.1))
    with pytest.raises(ValueError, match="different priors or prior scales"):
        MSGPolicy([[_stream("EE", 0), _stream("cube", 0, cfg=other)]])
    with pytest.raises(ValueError, match="unknown composer"):
        MSGPolicy([[_stream("EE", 0), _stream("cube", 0)]], ComposeConfig(composer="product"))
    with pytest.raises(ValueError, match="unknown"):
        MSGPolicy([[_stream("EE", 0), _stream("cube", 0)]], ComposeConfig(weighting="cosine"))


def test_particle_virtual_poses_are_carried_across_calls_and_reset_per_episode():
    skills = [[_stream("EE", 0), _stream("cube", 0, seed=1)]]
    ee, frames = _frames()
    starts = g.make_pose(torch.randn(5, 3, dtype=DT, generator=torch.Generator().manual_seed(0)) * 0.05
                         + torch.tensor([0.0, 0.0, 0.3], dtype=DT), ee[:, 3:].expand(5, 4))
    particles = ComposeConfig("flow", weighting="particle_2d", particles=6)
    policy = MSGPolicy(skills, particles, start_poses=starts, seed=1)
    first = policy.predict(ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([0]))
    parts = first.diagnostics.composed_particles  # (B, K, T, 7) composed world chunks
    assert parts.shape == (1, 6, 16, 7)
    carried = policy.virtual.clone()
    assert torch.allclose(carried[:, 1:], parts[:, 1:, 8])  # element T_a of each particle's chunk
    assert torch.equal(first.poses, parts[:, 0])  # the lead particle is executed
    lead_pose = policy._virtual_poses(ee, torch.tensor([0]))  # what the next call conditions on
    assert torch.equal(lead_pose[:, 0], ee)  # the lead: the true pose
    assert torch.equal(lead_pose[:, 1:], carried[:, 1:])  # the others: their carried virtual poses
    policy.reset()
    assert policy.virtual is None
    again = policy.predict(ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([0]))
    assert torch.equal(again.poses, first.poses)  # a new episode redraws the same population
    no_starts = MSGPolicy(skills, particles, seed=1)
    other = no_starts.predict(ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([0]))
    assert not torch.allclose(other.diagnostics.composed_particles[:, 1:], parts[:, 1:])  # starts matter


def test_policy_bundle_round_trip_is_bit_identical(tmp_path):
    from msgbench.compose.bundle import load_policy, save_policy
    from msgbench.policy.checkpoint import CheckpointError

    skills = [[_stream("EE", 0), _stream("cube", 0, seed=1)], [_stream("cube", 1, seed=2)]]
    ee, frames = _frames()
    starts = ee.expand(3, 7).clone()
    policy = MSGPolicy(skills, ComposeConfig("mcmc", weighting="logvar_2d", particles=3, mcmc_steps=2),
                       start_poses=starts, seed=4)
    back = load_policy(save_policy(policy, tmp_path / "bundle"))
    assert back.cfg == policy.cfg and back.weighting.name == "logvar_2d"
    for k in (0, 1):
        a = policy.predict(ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([k]))
        b = back.predict(ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([k]))
        assert torch.equal(a.poses, b.poses) and torch.equal(a.progress, b.progress)
    # a version-1 bundle kept the weighting beside the compose options: still read
    meta = json.loads((tmp_path / "bundle" / "policy.json").read_text())
    compose = {k: v for k, v in meta["compose"].items() if k not in ("weighting", "normalise_weights")}
    old = {**meta, "version": 1, "weighting": "logvar_2d", "normalise_weights": True, "compose": compose}
    (tmp_path / "bundle" / "policy.json").write_text(json.dumps(old))
    assert load_policy(tmp_path / "bundle").cfg == policy.cfg
    (tmp_path / "bundle" / "policy.json").write_text("{")
    with pytest.raises(CheckpointError, match="policy.json: cannot be read"):
        load_policy(tmp_path / "bundle")


def test_diagnostics_of_a_batch_in_two_skills():
    """Skill 0 composes two streams, skill 1 passes one through: the call's diagnostics hold
    skill 0's rows and NaN in the others, as each row gets alone."""
    skills = [[_stream("EE", 0), _stream("cube", 0, seed=1)], [_stream("cube", 1, seed=2)]]
    ee, frames = _frames()
    two = {n: p.expand(2, 7) for n, p in frames.items()}
    policy = MSGPolicy(skills, ComposeConfig("flow", weighting="linear"), seed=2)
    policy.reset([0, 1])
    both = policy.predict(ee.expand(2, 7), two, torch.ones(2, dtype=DT), skill=torch.tensor([1, 0])).diagnostics
    assert both.stream_samples.shape == (2, 2, 16, 7) and both.weights.shape == (2, 2, 7)
    assert bool(both.stream_samples[0].isnan().all()) and bool(both.weights[0].isnan().all())
    assert both.nfe == STEPS + 1 and both.particles is None  # the Euler steps and the final heads
    policy.reset([0, 1])
    alone = policy.predict(ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([0]), episodes=torch.tensor([1]))
    assert torch.equal(both.rows(slice(1, 2)).stream_samples, alone.diagnostics.stream_samples)
    policy.reset([0])
    assert policy.predict(ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([1])).diagnostics is None


@pytest.mark.parametrize("kind", ["mlp", "unet"])
def test_batched_particle_evaluation_matches_a_loop(kind):
    # One batched network pass over K particles (with per-particle virtual-pose conditions)
    # equals evaluating each particle on its own, to 1e-5.
    from msgbench.compose.streams import from_stream_model
    from msgbench.policy.single import stream_inputs

    cfg = StreamConfig(net=NetConfig(kind=kind, down_dims=(16, 32), hidden=64, layers=2))
    model = _stream("cube", 0, cfg=cfg).eval()
    ee, frames = _frames()
    frame, ee_local, _ = stream_inputs(model, ee, frames)
    K = 5
    gen = torch.Generator().manual_seed(0)
    virtual = g.to_local(ee[:, None].expand(1, K, 7) + torch.cat([0.02 * torch.randn(1, K, 3, generator=gen, dtype=DT),
                                                                  torch.zeros(1, K, 4, dtype=DT)], -1), frame[:, None])
    cond = model.condition(virtual[0], torch.ones(K, dtype=DT))[None]
    stream = from_stream_model(model, frame, ee_local, torch.ones(1, dtype=DT), cond=cond)
    z = stream.sample_prior_world(K, gen)
    with torch.no_grad():
        batched = stream.evaluate(z, torch.tensor(0.4, dtype=DT))
        for k in range(K):
            one = from_stream_model(model, frame, ee_local, torch.ones(1, dtype=DT), cond=cond[:, k:k + 1])
            single = one.evaluate(z[:, k:k + 1], torch.tensor(0.4, dtype=DT))
            assert torch.allclose(batched.velocity[:, k:k + 1], single.velocity, atol=1e-5)
            assert torch.allclose(batched.logvar[:, k:k + 1], single.logvar, atol=1e-5)
            assert torch.allclose(batched.progress[:, k:k + 1], single.progress, atol=1e-5)


@pytest.mark.parametrize("composer,weighting,particles", [
    ("ensemble", "exponential", 1), ("flow", "logvar_6d", 1), ("mcmc", "linear", 1), ("flow", "particle_2d", 4)])
def test_backends_agree_on_trained_streams(composer, weighting, particles):
    # The fused backend runs its loop in the networks' float32, the reference in float64 around them:
    # they agree to float32 rounding (1e-5 m, 1e-5 rad) and differ for another seed.
    skills = [[_stream("EE", 0), _stream("cube", 0, seed=1)]]
    ee, frames = _frames()
    starts = ee.expand(3, 7).clone()
    cfg = ComposeConfig(composer, weighting=weighting, particles=particles, steps=4, mcmc_steps=2)
    fused = MSGPolicy(skills, cfg, start_poses=starts, seed=5)
    ref = MSGPolicy(skills, cfg, start_poses=starts, seed=5, impl="reference")
    for _ in range(2):  # the second call conditions the particles on carried virtual poses
        a = fused.predict(ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([0]))
        b = ref.predict(ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([0]))
        assert a.poses.dtype == b.poses.dtype == DT
        assert torch.allclose(a.poses[..., :3], b.poses[..., :3], atol=1e-5), (a.poses - b.poses).abs().max()
        assert float(g.quat_angle(a.poses[..., 3:], b.poses[..., 3:]).max()) < 1e-5
        assert torch.allclose(a.progress, b.progress, atol=1e-5)
        assert torch.allclose(a.diagnostics.weights_chunk, b.diagnostics.weights_chunk, atol=1e-5)
        assert torch.allclose(a.diagnostics.stream_samples, b.diagnostics.stream_samples, atol=1e-5)
    other = MSGPolicy(skills, cfg, start_poses=starts, seed=6).predict(
        ee, frames, torch.ones(1, dtype=DT), skill=torch.tensor([0]))
    assert (other.poses[..., :3] - b.poses[..., :3]).abs().max() > 1e-3


def test_heads_alone_equal_the_full_forward():
    model = _stream("cube", 0).eval()
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(3, 16, 8, generator=gen, dtype=DT)
    z[..., 3:7] = z[..., 3:7] / z[..., 3:7].norm(dim=-1, keepdim=True)
    cond = torch.randn(3, 10, generator=gen, dtype=DT)
    with torch.no_grad():
        full = model(z, torch.tensor(1.0), cond)
        prog, lv = model.forward_heads(z, torch.tensor(1.0), cond)
    assert torch.equal(prog, full.progress) and torch.equal(lv, full.logvar)


def test_vmap_evaluation_equals_the_loop():
    from msgbench.compose.batched import evaluate_fields
    from msgbench.compose.streams import from_stream_model
    from msgbench.policy.single import stream_inputs

    models = [_stream("EE", 0).eval(), _stream("cube", 0, seed=1).eval()]
    ee, frames = _frames()
    streams = []
    for m in models:
        frame, ee_local, _ = stream_inputs(m, ee, frames)
        streams.append(from_stream_model(m, frame, ee_local, torch.ones(1, dtype=DT)))
    z = streams[0].sample_prior_world(3, torch.Generator().manual_seed(0))
    zm = torch.stack([s.to_model(z) for s in streams], dim=-2).float()
    with torch.no_grad():
        loop = evaluate_fields(streams, zm, torch.tensor(0.3), "loop")
        vmap = evaluate_fields(streams, zm, torch.tensor(0.3), "vmap")
    for a, b in zip(loop, vmap):
        assert a.shape == b.shape and torch.allclose(a, b, atol=1e-6)
    assert not torch.allclose(loop[0][..., 0, :], loop[0][..., 1, :])  # two different streams


def test_each_particles_prior_is_centred_on_its_own_virtual_pose():
    """As in training, where a pose prior is centred on the pose the stream is conditioned on:
    particle k's prior mean is its virtual pose, in the stream's frame (model units)."""
    from msgbench.compose.streams import from_stream_model

    model = _stream("cube", 0)
    ee, frames = _frames()
    gen = torch.Generator().manual_seed(4)
    virtual = g.make_pose(ee[:, None, :3] + 0.05 * torch.randn(1, 5, 3, dtype=DT, generator=gen),
                          g.quat_mul(ee[:, None, 3:].expand(1, 5, 4), g.quat_exp(0.2 * torch.randn(1, 5, 3, dtype=DT,
                                                                                                    generator=gen))))
    virtual[:, 0] = ee  # the lead particle: the true pose
    frame = frames["cube"]
    local = g.to_local(virtual, frame[:, None])  # (1, 5, 7)
    cond = model.condition(local.flatten(0, 1), torch.ones(5, dtype=DT), None).reshape(1, 5, -1)
    stream = from_stream_model(model, frame, g.to_local(ee, frame), torch.ones(1, dtype=DT), cond=cond,
                               particle_poses=local)
    means = stream.prior.particle_means()  # (1, 5, T, 8)
    T = model.cfg.horizon
    assert means.shape == (1, 5, T, 8)
    pos = model.norm.to_world("position", means[..., :3])
    assert torch.allclose(pos, local[:, :, None, :3].expand(1, 5, T, 3), atol=1e-12)
    assert torch.allclose(means[..., 3:7], local[:, :, None, 3:].expand(1, 5, T, 4), atol=1e-12)
    # its world image is the virtual pose itself, whatever the frame
    world, _ = stream.prior_world()
    assert torch.allclose(world[0, :, 0, :3], virtual[0, :, :3], atol=1e-9)
    # without per-particle poses every particle shares the true pose's prior, as before
    shared = from_stream_model(model, frame, g.to_local(ee, frame), torch.ones(1, dtype=DT), cond=cond)
    assert shared.prior.particle_means().shape == (1, 1, T, 8)
    assert torch.allclose(shared.prior.particle_means()[:, 0], means[:, 0])


def test_the_particle_policy_composes_streams_with_per_particle_priors():
    """MSGPolicy's chunk is the composition of streams whose priors sit on the particles'
    virtual poses (rebuilt here by hand from the same draws), not on the true EE pose."""
    from msgbench.compose.composers import compose
    from msgbench.compose.streams import from_stream_model

    skills = [[_stream("EE", 0), _stream("cube", 0, seed=1)]]
    ee, frames = _frames()
    grip = torch.ones(1, dtype=DT)
    starts = g.make_pose(ee[:, :3] + torch.tensor([[0.1, 0.0, 0.0], [0.0, -0.1, 0.0], [0.0, 0.0, 0.1]], dtype=DT),
                         ee[:, 3:].expand(3, 4))
    policy = MSGPolicy(skills, ComposeConfig("ensemble", weighting="particle_2d", particles=4), start_poses=starts,
                       seed=0)
    policy.reset()
    chunk = policy.predict(ee, frames, grip, skill=torch.tensor([0]))
    policy.reset()
    virtual = policy._virtual_poses(ee, torch.tensor([0]))  # the same first draws as inside predict

    def composed(centred: bool) -> torch.Tensor:
        streams = []
        for model in skills[0]:
            frame = frames[model.frame]
            local = g.to_local(virtual, frame[:, None])
            cond = model.condition(local.flatten(0, 1), grip.expand(4), None).reshape(1, 4, -1)
            streams.append(from_stream_model(model, frame, g.to_local(ee, frame), grip, cond=cond,
                                             particle_poses=local if centred else None))
        gen = torch.Generator()
        gen.set_state(policy.generator.get_state())
        return compose(streams, policy.weighting, policy.cfg, generator=gen).state[:, 0, :, :7]

    assert torch.allclose(chunk.poses, composed(True), atol=1e-9)
    assert not torch.allclose(chunk.poses, composed(False), atol=1e-4)
