"""Dense descriptor backbones behind one interface.

A backbone describes an RGB image at given pixels:

- ``describe(rgb, uv) -> (N, C)`` float32 unit vectors, for the pixels of a query image;
- ``describe_reference(rgb, uv) -> (A, M, C)``: the reference pixels' descriptors under A
  variants (orientations for SIFT; A = 1 for DINO). Matching takes the best variant.

Similarity is the dot product. ``sift`` needs no weights; ``dino`` lives in
:mod:`msgbench.perception.dino`.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from msgbench.perception.dino import load_dino


class Backbone(Protocol):
    name: str

    def describe(self, rgb: np.ndarray, uv: np.ndarray) -> np.ndarray: ...

    def describe_reference(self, rgb: np.ndarray, uv: np.ndarray) -> np.ndarray: ...


def unit(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return (x / np.maximum(np.linalg.norm(x, axis=axis, keepdims=True), 1e-8)).astype(np.float32)


class SiftBackbone:
    """OpenCV SIFT descriptors on a dense grid, with a colour term.

    Dense SIFT has no orientation assignment, so the reference is described at
    ``orientations`` evenly spaced angles (in-plane rotation of the object) and the query
    at angle 0. SIFT sees grey levels only; a textured box's faces differ by hue, so each
    descriptor is appended ``colour_weight`` times the pixel's mean chromaticity
    (r, g minus 1/3) over a window of ``1.5 size``, then renormalised.

    Args:
        size: keypoint diameter (pixels); the descriptor window is about 4.5 size wide.
        orientations: reference angles (A).
        colour_weight: weight of the chromaticity term (0: plain SIFT).
    """

    name = "sift"

    def __init__(self, size: float = 3.0, orientations: int = 12, colour_weight: float = 4.5):
        import cv2

        self.size, self.orientations, self.colour_weight = float(size), int(orientations), float(colour_weight)
        self._sift = cv2.SIFT_create()

    def _sift_at(self, grey: np.ndarray, uv: np.ndarray, angle: float) -> np.ndarray:
        import cv2

        kps = [cv2.KeyPoint(float(x), float(y), self.size, float(angle)) for x, y in uv]
        kept, desc = self._sift.compute(grey, kps)
        if desc is None or len(kept) != len(uv):
            raise RuntimeError(f"OpenCV dropped {len(uv) - len(kept or [])} of {len(uv)} dense keypoints")
        return unit(desc.astype(np.float32))

    def _colour(self, rgb: np.ndarray, uv: np.ndarray) -> np.ndarray:
        import cv2

        f = rgb.astype(np.float32) + 1.0
        chroma = f[..., :2] / f.sum(-1, keepdims=True)
        k = max(int(1.5 * self.size) | 1, 3)
        mean = cv2.blur(chroma, (k, k))
        col = np.clip(np.round(uv[:, 0]).astype(int), 0, rgb.shape[1] - 1)
        row = np.clip(np.round(uv[:, 1]).astype(int), 0, rgb.shape[0] - 1)
        return mean[row, col] - 1.0 / 3.0

    def _describe(self, rgb: np.ndarray, uv: np.ndarray, angles) -> np.ndarray:
        import cv2

        grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
        colour = self.colour_weight * self._colour(rgb, uv)
        return np.stack([unit(np.concatenate([self._sift_at(grey, uv, a), colour], -1)) for a in angles])

    def describe(self, rgb: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """(N, 130) descriptors at pixels uv (N, 2) of rgb (H, W, 3) uint8."""
        return self._describe(rgb, np.asarray(uv, dtype=np.float64), [0.0])[0]

    def describe_reference(self, rgb: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """(A, M, 130): at ``orientations`` angles."""
        angles = np.arange(self.orientations) * 360.0 / self.orientations
        return self._describe(rgb, np.asarray(uv, dtype=np.float64), angles)


BACKBONES = ("sift", "dino")


def make_backbone(name: str, **kwargs) -> Backbone:
    """A backbone by name: ``sift`` or ``dino`` (kwargs go to its constructor / loader)."""
    if name == "sift":
        return SiftBackbone(**kwargs)
    if name == "dino":
        return load_dino(**kwargs)
    raise ValueError(f"unknown backbone {name!r}; choose one of {', '.join(BACKBONES)}")
