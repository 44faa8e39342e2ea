"""Per-episode random streams and the batch's device guard (no simulator)."""

import pytest
import torch

from msgbench.policy import rng
from msgbench.tasks.env import make_envs
from msgbench.tasks.registry import get_task


def test_a_row_draws_the_same_numbers_alone_and_in_a_batch():
    seeds = [10000, 10001, 10002, 10003]
    batch = rng.EpisodeGenerators.seeded(7, seeds)
    together = [rng.randn(4, 2, 3, generator=batch, dtype=torch.float64), rng.randint(9, (4, 5), generator=batch)]
    for b, s in enumerate(seeds):
        alone = rng.EpisodeGenerators.seeded(7, [s])
        assert torch.equal(rng.randn(1, 2, 3, generator=alone, dtype=torch.float64), together[0][b:b + 1])
        assert torch.equal(rng.randint(9, (1, 5), generator=alone), together[1][b:b + 1])
    # a view of some rows advances exactly those episodes' streams
    batch = rng.EpisodeGenerators.seeded(7, seeds)
    rng.randn(2, 3, generator=batch.rows(torch.tensor([1, 3])))
    after = rng.randn(4, 3, generator=batch)
    fresh = rng.EpisodeGenerators.seeded(7, seeds)
    first = rng.randn(4, 3, generator=fresh)
    assert torch.equal(after[0], first[0]) and torch.equal(after[2], first[2])
    assert not torch.equal(after[1], first[1])


def test_episode_seeds_differ_by_policy_seed_and_episode():
    pairs = [(s, e) for s in range(3) for e in (0, 1, 10000, 10001)]
    assert len({rng.episode_seed(s, e) for s, e in pairs}) == len(pairs)
    assert rng.episode_seed(0, 10000) == rng.episode_seed(0, 10000)  # stable
    assert 0 <= rng.episode_seed(2**40, 2**40) < 2**63


def test_a_plain_generator_keeps_torch_draws():
    a = rng.randn(3, 4, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, torch.randn(3, 4, generator=torch.Generator().manual_seed(1)))
    with pytest.raises(ValueError, match="batch first"):
        rng.randn(3, 4, generator=rng.EpisodeGenerators.seeded(0, [1, 2]))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_physx_cuda_without_cuda_is_a_clear_error():
    with pytest.raises(RuntimeError, match="physx_cuda' needs a CUDA GPU.*physx_cpu"):
        make_envs(get_task("PickCube"), 4, sim_backend="physx_cuda")
