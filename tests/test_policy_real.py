"""Streams trained on real PickCube demos: they reproduce the demos and drive the rollout loop.

The reproduction checks use skill 0's object-frame stream of the session's UNET set
(tests/streams.py: the default network, trained on three demos); the rollout needs a stream
per skill but not good ones, so it drives the SMALL_UNET set's.
"""

import pytest
import torch

from msgbench.data.dataset import stream_samples
from msgbench.policy.baselines import baseline_streams
from msgbench.policy.chunk_error import chunk_errors
from msgbench.policy.single import SingleStreamPolicy
from msgbench.policy.store import get_stream
from msgbench.policy.train import build_stream, flow_loss
from msgbench.tasks.env import make_env
from msgbench.tasks.registry import get_task
from msgbench.tasks.rollout import EVAL_SEED_START, RolloutConfig, run_episode
from tests.streams import SMALL_UNET, UNET

pytestmark = [pytest.mark.slow, pytest.mark.sim]


@pytest.fixture(scope="module")
def unet(trained_streams):
    return trained_streams(UNET)


@pytest.fixture(scope="module")
def demos(unet):
    return unet.demos


@pytest.fixture(scope="module")
def grasp_stream(unet):
    """Skill 0 (reach and grasp) in the cube frame."""
    return unet.streams(baseline_streams(get_task("PickCube"), "object_frame")[:1])[0]


def test_stream_reproduces_its_demos_and_beats_the_untrained_loss(demos, grasp_stream):
    model = grasp_stream
    samples = stream_samples(demos.demos, 0, "cube", model.cfg.horizon)
    untrained = build_stream(samples, model.cfg, frame="cube", skill=0, task="PickCube")
    assert flow_loss(model, samples) < 0.5 * flow_loss(untrained, samples)
    z1, heads = model.sample(samples.obs, samples.gripper_now, steps=10,
                             generator=torch.Generator().manual_seed(0))
    _, grip = model.to_local_poses(z1)
    err, err_untrained = (chunk_errors(m, demos.demos, 0, steps=10) for m in (model, untrained))
    assert len(err) == len(samples) and 0 <= float(err.progress.min()) <= float(err.progress.max()) <= 1
    assert float(err.pos.mean()) < 0.02, float(err.pos.mean())  # metres, at the training states
    assert float(err_untrained.pos.mean()) > 3 * float(err.pos.mean())
    executed = torch.where(grip >= 0, 1.0, -1.0).to(grip.dtype)  # the policy executes the sign
    assert float((executed == samples.gripper).double().mean()) > 0.9
    assert float((heads.progress - samples.progress).abs().mean()) < 0.15


def test_streams_are_cached_by_content_key(demos, grasp_stream, demo_cache):
    spec = get_task("PickCube")
    choice = baseline_streams(spec, "object_frame")[0]
    again, cached = get_stream(demos, choice, UNET.cfg, UNET.train, root=demo_cache)
    assert cached
    obs = torch.tensor([[0.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    a = again.sample(obs, torch.ones(1, dtype=torch.float64), steps=2, generator=torch.Generator().manual_seed(1))
    b = grasp_stream.sample(obs, torch.ones(1, dtype=torch.float64), steps=2,
                                 generator=torch.Generator().manual_seed(1))
    assert torch.equal(a[0], b[0])


def test_single_stream_policy_drives_the_rollout(trained_streams):
    spec = get_task("PickCube")
    object_streams = trained_streams(SMALL_UNET).streams(baseline_streams(spec, "object_frame"))
    env = make_env(spec)
    try:
        ep = run_episode(spec, env, SingleStreamPolicy(object_streams), EVAL_SEED_START,
                         RolloutConfig(stop_on_success=True, max_steps=48))
    finally:
        env.close()
    assert ep.steps == 48 and len(ep.calls) == 6
    moved = float((ep.trajectory[-1, :3] - ep.trajectory[0, :3]).norm())
    assert moved > 0.05  # the policy's chunks were executed: the TCP travelled towards the cube
    samples = ep.diagnostics[0].stream_samples
    assert samples.shape == (1, 1, 16, 7)
    assert torch.isfinite(samples).all()
    assert torch.allclose(samples[..., 3:].norm(dim=-1), torch.ones(1, 1, 16, dtype=samples.dtype), atol=1e-6)
