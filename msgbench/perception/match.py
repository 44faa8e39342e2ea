"""Matching reference keypoints to query pixels by descriptor similarity."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

VOTERS = 64  # reference keypoints that vote on the orientation


@dataclasses.dataclass
class Matches:
    """Putative correspondences: reference keypoint ``ref[i]`` <-> query pixel ``query[i]``.

    Attributes:
        ref, query: (K,) int indices. score: (K,) cosine similarity.
        variant: the reference variant (orientation) these matches were made with.
    """

    ref: np.ndarray
    query: np.ndarray
    score: np.ndarray
    variant: int

    def __len__(self) -> int:
        return len(self.ref)


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


def vote(reference: np.ndarray, query: np.ndarray, top: int = 2) -> list[int]:
    """The ``top`` best reference variants, best first, at least 2 variants apart (circularly).

    The object moves as a whole, so one in-plane orientation fits all its keypoints: a
    variant's vote is the mean best similarity of (up to ``VOTERS``, evenly spaced)
    reference keypoints.

    Args:
        reference: (A, M, C) unit descriptors. query: (N, C) unit descriptors.
    """
    A, M = reference.shape[:2]
    if A == 1 or len(query) == 0:
        return [0]
    voters = np.linspace(0, M - 1, min(M, VOTERS)).round().astype(int)
    votes = (_t(reference[:, voters]) @ _t(query).T).amax(2).mean(1).numpy()
    chosen: list[int] = []
    for a in np.argsort(-votes):
        if all(min(abs(a - c), A - abs(a - c)) >= 2 for c in chosen):
            chosen.append(int(a))
        if len(chosen) == top:
            break
    return chosen


def match(reference: np.ndarray, query: np.ndarray, variant: int = 0, *, min_score: float = 0.5) -> Matches:
    """Mutual nearest neighbours between reference and query descriptors.

    The reference descriptors are those of ``variant`` and its two circular neighbours
    (the best of the three per pair). A pair (m, n) is kept when n is m's best query, m
    is n's best reference, and their similarity is at least ``min_score``.

    Args:
        reference: (A, M, C) unit descriptors of the reference keypoints, A variants.
        query: (N, C) unit descriptors of the query pixels.

    Returns:
        the :class:`Matches` (possibly empty).
    """
    A, M = reference.shape[:2]
    if len(query) == 0 or M == 0:
        empty = np.zeros(0, dtype=int)
        return Matches(empty, empty, np.zeros(0, np.float32), variant)
    variants = sorted({(variant - 1) % A, variant, (variant + 1) % A})
    sim = (_t(reference[variants]) @ _t(query).T).amax(0)  # (M, N)
    score, q = sim.max(1)
    back = sim.argmax(0)  # each query's best reference
    m = torch.arange(M)
    keep = (back[q] == m) & (score >= min_score)
    return Matches(m[keep].numpy(), q[keep].numpy(), score[keep].numpy(), variant)
