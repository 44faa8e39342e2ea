"""Rigid frames from 3D correspondences: Kabsch inside RANSAC.

Conventions: ``local`` points are in the object's frame, ``world`` points in the world,
both (N, 3) float64 metres; a fit is the pose T with ``world ~ R @ local + t``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation


@dataclasses.dataclass
class RigidFit:
    """A rigid transform and its support.

    Attributes:
        rotation: scipy Rotation R. translation: (3,) t, metres.
        inliers: (N,) bool, the correspondences within the final threshold.
        rmse: root mean square residual (m) over the inliers.
    """

    rotation: Rotation
    translation: np.ndarray
    inliers: np.ndarray
    rmse: float

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    def pose(self) -> np.ndarray:
        """(7,) [x, y, z, qw, qx, qy, qz]."""
        return np.concatenate([self.translation, self.rotation.as_quat(scalar_first=True)])

    def apply(self, local: np.ndarray) -> np.ndarray:
        return self.rotation.apply(local) + self.translation


def kabsch(local: np.ndarray, world: np.ndarray, weights: np.ndarray | None = None) -> tuple[Rotation, np.ndarray]:
    """Least-squares rotation and translation with ``world ~ R local + t`` (N >= 3, not collinear)."""
    w = np.ones(len(local)) if weights is None else np.asarray(weights, dtype=np.float64)
    c_local = np.average(local, axis=0, weights=w)
    c_world = np.average(world, axis=0, weights=w)
    rot, _ = Rotation.align_vectors(world - c_world, local - c_local, weights=w)
    return rot, c_world - rot.apply(c_local)


def kabsch_batch(local: np.ndarray, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kabsch for many small point sets at once: (H, K, 3) pairs -> R (H, 3, 3), t (H, 3).

    The same least-squares solution as :func:`kabsch` (SVD of the cross-covariance, with
    the reflection removed), vectorised for RANSAC's minimal samples.
    """
    c_local, c_world = local.mean(1, keepdims=True), world.mean(1, keepdims=True)
    cov = np.einsum("hki,hkj->hij", world - c_world, local - c_local)
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, 2] *= d[:, None]
    rot = u @ vt
    return rot, c_world[:, 0] - np.einsum("hij,hj->hi", rot, c_local[:, 0])


def _pairwise(x: np.ndarray) -> np.ndarray:
    """(H, 3, 3) triplets -> (H, 3) distances of pairs (0,1), (0,2), (1,2)."""
    return np.linalg.norm(x[:, [0, 0, 1]] - x[:, [1, 2, 2]], axis=-1)


def ransac_rigid(local: np.ndarray, world: np.ndarray, *, threshold: float = 0.006, samples: int = 1000,
                 max_hypotheses: int = 100, min_area: float = 2e-5, rng: np.random.Generator | None = None,
                 extra: list[tuple[Rotation, np.ndarray]] | None = None) -> RigidFit | None:
    """Robust rigid fit to correspondences with outliers.

    Minimal samples are triplets. A triplet is fitted only if it is rigid (its three
    pairwise distances agree within ``threshold`` in both frames) and not degenerate
    (its world triangle has twice-area >= ``min_area`` m^2): with many outliers this
    rejects most bad triplets without a fit. The kept triplets are fitted at once
    (:func:`kabsch_batch`) and scored by their inlier counts; the best is refitted with
    :func:`kabsch` (scipy's ``Rotation.align_vectors``) on its inliers, three times, the
    last at half the threshold.

    Args:
        local, world: (N, 3) corresponding points.
        threshold: inlier distance (m).
        samples: triplets drawn. max_hypotheses: at most this many rigid triplets are fitted.
        rng: the random source (default: seeded 0, so a call is deterministic).
        extra: more hypotheses (rotation, translation) to score, e.g. the last good frame.

    Returns:
        The fit, or None when fewer than 3 correspondences or no hypothesis has 3 inliers.
    """
    local, world = np.asarray(local, dtype=np.float64), np.asarray(world, dtype=np.float64)
    n = len(local)
    if n < 3:
        return None
    rng = rng or np.random.default_rng(0)
    idx = np.argsort(rng.random((samples, n)), axis=1)[:, :3] if n <= 64 else rng.integers(0, n, (samples, 3))
    idx = idx[(idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])]
    a, b = local[idx], world[idx]
    area = np.linalg.norm(np.cross(b[:, 1] - b[:, 0], b[:, 2] - b[:, 0]), axis=-1)
    rigid = np.flatnonzero((np.abs(_pairwise(a) - _pairwise(b)).max(-1) < threshold) & (area >= min_area))
    rots, ts = kabsch_batch(a[rigid[:max_hypotheses]], b[rigid[:max_hypotheses]])
    for rot, t in extra or []:
        rots = np.concatenate([rots, rot.as_matrix()[None]])
        ts = np.concatenate([ts, np.asarray(t, dtype=np.float64)[None]])
    if len(rots) == 0:
        return None
    residual = np.linalg.norm(np.einsum("hij,nj->hni", rots, local) + ts[:, None] - world, axis=-1)
    counts = (residual < threshold).sum(1)
    h = int(counts.argmax())
    if counts[h] < 3:
        return None
    rot, t = Rotation.from_matrix(rots[h]), ts[h]
    inliers = np.zeros(n, bool)
    for thr in (threshold, threshold, 0.5 * threshold):
        new = np.linalg.norm(rot.apply(local) + t - world, axis=1) < thr
        if new.sum() < 3:
            break
        inliers = new
        rot, t = kabsch(local[inliers], world[inliers])
    residual = np.linalg.norm(rot.apply(local[inliers]) + t - world[inliers], axis=1)
    return RigidFit(rot, t, inliers, float(np.sqrt(np.mean(residual ** 2))) if len(residual) else float("inf"))
