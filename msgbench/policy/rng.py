"""Random draws that do not depend on the batch: one generator per episode.

A batch of B episodes draws its noise row by row, each row from its own episode's
generator, so an episode sees the same numbers whether it runs alone or beside others
(docs/design.md, "Batch first"). Every policy and composer draws through :func:`randn` and
:func:`randint`, which take either a plain ``torch.Generator`` (one stream for the whole
tensor, as torch draws it) or :class:`EpisodeGenerators` (one stream per leading row).

Draws are made on the generators' CPU and then moved to ``device`` (the caller's inputs'):
the numbers of an episode are then the same on every device, bit for bit, and one CPU
generator per episode costs nothing to keep (docs/design.md, "Devices").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch


def episode_seed(seed: int, episode: int) -> int:
    """A 63-bit seed for episode ``episode`` of a policy seeded ``seed``: distinct pairs give
    unrelated streams (numpy's SeedSequence hashing), and it is stable across machines."""
    state = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(episode) & 0xFFFFFFFF]).generate_state(2)
    return (int(state[0]) << 31 | int(state[1]) >> 1) & (2**63 - 1)


class EpisodeGenerators:
    """One ``torch.Generator`` per episode (row). ``rows(idx)`` views a subset: the same
    generator objects, so drawing through the view advances those episodes' streams."""

    def __init__(self, generators: Sequence[torch.Generator]):
        self.generators = list(generators)

    @classmethod
    def seeded(cls, seed: int, episodes: Sequence[int]) -> EpisodeGenerators:
        """Generators for the episodes ``episodes`` (their reset seeds) of a policy seeded ``seed``."""
        gens = []
        for e in episodes:
            gen = torch.Generator()
            gen.manual_seed(episode_seed(seed, e))
            gens.append(gen)
        return cls(gens)

    def __len__(self) -> int:
        return len(self.generators)

    def rows(self, idx) -> EpisodeGenerators:
        """The generators of rows ``idx`` (a sequence or a 1-D index tensor), in that order."""
        idx = idx.tolist() if isinstance(idx, torch.Tensor) else list(idx)
        return EpisodeGenerators([self.generators[int(i)] for i in idx])


Generator = torch.Generator | EpisodeGenerators | None  # what every draw accepts


def for_episodes(seed: int, episodes: Sequence[int] | None) -> Generator:
    """A policy's random source after ``reset(episodes)``: one generator per episode, or
    without episodes one generator seeded ``seed`` for the whole batch."""
    if episodes is None:
        gen = torch.Generator()
        gen.manual_seed(seed)
        return gen
    return EpisodeGenerators.seeded(seed, episodes)


def rows(source, idx):
    """``source`` restricted to rows ``idx``: a plain generator (or None) is shared by every row."""
    return source.rows(idx) if isinstance(source, EpisodeGenerators) else source


def _check(source: EpisodeGenerators, shape: Sequence[int]) -> None:
    if not shape or shape[0] != len(source):
        raise ValueError(f"a per-episode draw needs the batch first: shape {tuple(shape)} for {len(source)} episodes")


def _to(x: torch.Tensor, device) -> torch.Tensor:
    return x if device is None else x.to(device)


def randn(*shape: int, generator=None, dtype: torch.dtype | None = None,
          device: torch.device | str | None = None) -> torch.Tensor:
    """``torch.randn(*shape)`` drawn on the CPU, then on ``device`` (None: left on the CPU);
    with EpisodeGenerators, row b of the leading dim from episode b's generator."""
    if isinstance(generator, EpisodeGenerators):
        _check(generator, shape)
        draws = [torch.randn(*shape[1:], generator=g, dtype=dtype)  # cpu: each episode's CPU generator
                 for g in generator.generators]
        return _to(torch.stack(draws), device)
    return _to(torch.randn(*shape, generator=generator, dtype=dtype), device)  # cpu: on the CPU generator, then moved


def randint(high: int, shape: Sequence[int], generator=None,
            device: torch.device | str | None = None) -> torch.Tensor:
    """``torch.randint(high, shape)`` drawn on the CPU, then on ``device`` (None: left on the
    CPU); with EpisodeGenerators, row b from episode b's generator."""
    if isinstance(generator, EpisodeGenerators):
        _check(generator, shape)
        draws = [torch.randint(high, tuple(shape[1:]), generator=g)  # cpu: each episode's CPU generator
                 for g in generator.generators]
        return _to(torch.stack(draws), device)
    return _to(torch.randint(high, tuple(shape), generator=generator), device)  # cpu: on the CPU generator, then moved
