"""Batched evaluation: an episode's result does not depend on its batch or its neighbours.

Real PickCube demos, real trained UNet streams (the session's SMALL_UNET set,
tests/streams.py: the convolutions whose kernels depend on the batch), real ManiSkill
envs: the same 4 seeds as one batch of 4 and as 4 batches of 1 give the same successes,
steps and executed actions.
"""

import pytest
import torch

from msgbench.compose.config import ComposeConfig
from msgbench.compose.policy import MSGPolicy
from msgbench.policy.baselines import baseline_streams
from msgbench.policy.replay import DemoReplayPolicy
from msgbench.policy.single import SingleStreamPolicy
from msgbench.run.stages import EVAL_DTYPE
from msgbench.tasks.env import make_env, make_envs, read_frames
from msgbench.tasks.registry import get_task
from msgbench.tasks.rollout import VAL_SEED_START, RolloutConfig, run_episodes
from tests.streams import SMALL_UNET

pytestmark = [pytest.mark.slow, pytest.mark.sim]
SEEDS = [VAL_SEED_START + i for i in range(4)]
# 32 steps: 4 policy calls an episode, each on the state the previous chunks left
ROLLOUT = RolloutConfig(stop_on_success=True, max_steps=32, record_chunks=True)
ACTION_TOL = 1e-5


@pytest.fixture(scope="module")
def skills(trained_streams):
    return [[s.to(EVAL_DTYPE) for s in skill] for skill in trained_streams(SMALL_UNET).skills()]


@pytest.fixture(scope="module")
def envs():
    spec = get_task("PickCube")
    batch = make_envs(spec, len(SEEDS))
    yield batch
    batch.close()


@pytest.fixture(scope="module")
def env():
    """One plain env, for the episodes run alone (each reset from its seed)."""
    single = make_env(get_task("PickCube"))
    yield single
    single.close()


def _policies(skills, pick_demos):
    starts = torch.stack([torch.as_tensor(d.ee_pose[0]) for d in pick_demos.demos])
    spec = get_task("PickCube")
    targets = [c.frame for c in baseline_streams(spec, "object_frame")]
    object_frame = [next(s for s in skill if s.frame == f) for skill, f in zip(skills, targets)]
    return {
        "object_frame": SingleStreamPolicy(object_frame, seed=3),
        "msg_ensemble": MSGPolicy(skills, ComposeConfig("ensemble", weighting="exponential"), seed=3),
        "msg_mcmc": MSGPolicy(skills, ComposeConfig("mcmc", weighting="logvar_2d"), seed=3),
        "particle_2d": MSGPolicy(skills, ComposeConfig("flow", weighting="particle_2d", particles=4),
                                 start_poses=starts, seed=3),
        "replay": DemoReplayPolicy(pick_demos.demos[0]),
    }


def _actions(ep) -> torch.Tensor:
    """The executed elements of every chunk, (steps, 7), and their gripper."""
    parts, grips = [], []
    for call, nxt, chunk in zip(ep.calls, ep.calls[1:] + [ep.steps], ep.chunks):
        parts.append(chunk.poses[0, :nxt - call])
        grips.append(chunk.gripper[0, :nxt - call])
    return torch.cat(parts), torch.cat(grips)


@pytest.mark.parametrize("name", ["object_frame", "msg_ensemble", "msg_mcmc", "particle_2d", "replay"])
def test_an_episode_is_the_same_alone_and_in_a_batch(name, skills, pick_demos, envs, env):
    spec = get_task("PickCube")
    policy = _policies(skills, pick_demos)[name]
    together = run_episodes(spec, envs, policy, SEEDS, ROLLOUT)
    alone = [run_episodes(spec, env, policy, [s], ROLLOUT)[0] for s in SEEDS]
    for a, b in zip(together, alone):
        assert (a.seed, a.success, a.steps, a.skill_timeouts) == (b.seed, b.success, b.steps, b.skill_timeouts)
        assert torch.equal(a.skill, b.skill)
        pa, ga = _actions(a)
        pb, gb = _actions(b)
        assert pa.shape == pb.shape and (pa - pb).abs().max() <= ACTION_TOL, (pa - pb).abs().max()
        assert torch.equal(ga, gb)
        assert (a.trajectory - b.trajectory).abs().max() <= ACTION_TOL
    # episodes differ from each other: per-episode noise, not one stream copied to all
    assert len({tuple(ep.trajectory[-1, :3].tolist()) for ep in together}) == len(SEEDS)


def test_an_ended_env_is_frozen_and_the_batch_runs_on(skills, pick_demos, envs):
    spec = get_task("PickCube")
    policy = SingleStreamPolicy([s[-1] for s in skills], seed=0)
    eps = run_episodes(spec, envs, policy, SEEDS, RolloutConfig(max_steps=20, stop_on_success=False))
    assert all(ep.steps == 20 and ep.trajectory.shape == (21, 7) for ep in eps)
    short = run_episodes(spec, envs, policy, SEEDS, RolloutConfig(stop_on_success=True, max_steps=12))
    assert all(ep.steps == 12 and len(ep.gripper) == 12 and ep.skill.shape == (12,) for ep in short)
    with pytest.raises(ValueError, match="3 seeds for a batch of 4"):
        run_episodes(spec, envs, policy, SEEDS[:3], ROLLOUT)


@pytest.mark.parametrize("name", ["object_frame", "msg_ensemble", "msg_mcmc", "particle_2d", "replay"])
def test_one_call_serves_envs_in_different_skills(name, skills, pick_demos, envs):
    """Rows of one call in skills [0, 1, 1, 0] get what each gets alone (its own first call)."""
    spec = get_task("PickCube")
    envs.reset(SEEDS)
    held = {n: envs.read(lambda e, n=n: read_frames(spec, e)[n]) for n in read_frames(spec, envs.envs[0])}
    ee, grip = held["EE"], torch.ones(len(SEEDS), dtype=torch.float64)
    skill = torch.tensor([0, 1, 1, 0])
    policy = _policies(skills, pick_demos)[name]
    policy.reset(SEEDS)
    together = policy.predict(ee, held, grip, skill=skill)
    policy.reset(SEEDS)
    for b in range(len(SEEDS)):
        alone = policy.predict(ee[b:b + 1], {n: p[b:b + 1] for n, p in held.items()}, grip[b:b + 1],
                               skill=skill[b:b + 1], episodes=torch.tensor([b]))
        assert (together.poses[b:b + 1] - alone.poses).abs().max() <= ACTION_TOL
        assert torch.equal(together.gripper[b:b + 1], alone.gripper)
        assert (together.progress[b:b + 1] - alone.progress).abs().max() <= ACTION_TOL
    # the two skills' rows really come from different streams
    assert not torch.allclose(together.poses[0], together.poses[1])


def test_success_once_and_success_at_end(pick_demos):
    """A replayed demo succeeds; run to the budget it records the step of its first success
    (where a stop-at-success run ends) and info["success"] at its last step."""
    spec = get_task("PickCube")
    demo = pick_demos.demos[0]
    policy = DemoReplayPolicy(demo)
    env = make_envs(spec, 1)
    try:
        stopped = run_episodes(spec, env, policy, [demo.seed], RolloutConfig(stop_on_success=True))[0]
        full = run_episodes(spec, env, policy, [demo.seed], RolloutConfig(stop_on_success=False))[0]
        at_first = run_episodes(spec, env, policy, [demo.seed],
                                RolloutConfig(stop_on_success=False, max_steps=stopped.steps))[0]
    finally:
        env.close()
    assert stopped.success and stopped.success_at_end is None and stopped.success_step == stopped.steps
    assert full.success and full.success_step == stopped.steps
    assert full.steps == spec.max_episode_steps > stopped.steps  # ran on past its success
    assert isinstance(full.success_at_end, bool)
    assert torch.equal(full.trajectory[:stopped.steps + 1], stopped.trajectory)  # the same episode, longer
    assert at_first.success_at_end is True and at_first.steps == stopped.steps
