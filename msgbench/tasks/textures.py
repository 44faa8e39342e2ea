"""Procedural textures that local descriptors can lock on to.

Plain-coloured primitives give keypoints almost nothing to match, and a plain cube looks
the same under 24 rotations. These textures are multi-scale noise (distinct structure at
every scale, so no two patches look alike) tinted per face with six well-separated hues,
so each face of a box, and so the box's orientation, can be told apart.

SAPIEN's box primitive maps its faces onto a 4 x 3 cross in UV space: +z at cell
(col 1, row 1), -z (3, 1), +x (2, 1), -x (0, 1), +y (1, 2), -y (1, 0). The six used
cells get the six palette hues; the unused cells (and other primitives, whose UVs cover
the whole square) get random hues.
"""

from __future__ import annotations

import colorsys
import hashlib

import numpy as np

CELL = 64  # texture pixels per UV cell
BOX_FACE_CELLS = ((1, 1), (3, 1), (2, 1), (0, 1), (1, 2), (1, 0))  # (col, row) of +z -z +x -x +y -y
FACE_HUES = (0.17, 0.32, 0.47, 0.62, 0.77, 0.92)  # yellow-green to pink: clear of the wooden table's orange
FACE_ORDER = (0, 3, 1, 4, 2, 5)  # palette slot of +z -z +x -x +y -y: opposite faces 3 slots apart


def seed_of(*parts: object) -> int:
    """A stable 32-bit seed from names and numbers (Python's hash() is salted per process)."""
    return int.from_bytes(hashlib.sha256(repr(parts).encode()).digest()[:4], "little")


def noise_luminance(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32 in [0.05, 1]: smoothed noise summed over three scales."""
    import cv2

    lum = np.zeros(shape, np.float32)
    for sigma, weight in ((CELL / 8, 1.0), (CELL / 16, 0.7), (CELL / 32, 0.4)):
        n = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigma)
        lum += weight * n / n.std()
    return np.clip(0.5 + lum / 3.0, 0.05, 1.0)


def face_hues(rng: np.random.Generator, index: int = 0, hue_shift: float = 0.0) -> np.ndarray:
    """(3, 4) hue in [0, 1) per UV cell.

    Box face f (in ``BOX_FACE_CELLS`` order) of object ``index`` gets
    ``FACE_HUES[(FACE_ORDER[f] + index) % 6]``: the faces of one box differ, opposite faces
    (which a half turn swaps) most, and up to six objects of a scene differ on every face.
    """
    hues = rng.random((3, 4))
    for f, (col, row) in enumerate(BOX_FACE_CELLS):
        hues[row, col] = FACE_HUES[(FACE_ORDER[f] + index) % 6]
    return (hues + hue_shift) % 1.0


def object_texture(seed: int, index: int = 0, hue_shift: float = 0.0, pattern_seed: int | None = None) -> np.ndarray:
    """(3 * CELL, 4 * CELL, 4) uint8 RGBA texture for one object.

    Args:
        seed: picks the luminance pattern (unless ``pattern_seed`` is given) and the hues of
            the UV cells that no box face uses.
        index: the object's index in its scene (see :func:`face_hues`).
        hue_shift: added to every hue (turns): a colour variant of the same object.
        pattern_seed: seed of the luminance pattern; None: ``seed``.
    """
    rng = np.random.default_rng(seed)
    hues = face_hues(rng, index, hue_shift)
    lum = noise_luminance((3 * CELL, 4 * CELL), np.random.default_rng(seed if pattern_seed is None else pattern_seed))
    rgb = np.array([[colorsys.hsv_to_rgb(h, 0.85, 1.0) for h in row] for row in hues])
    rgb = np.kron(rgb, np.ones((CELL, CELL, 1))) * lum[..., None]
    return rgba(rgb * 255)


def surface_texture(seed: int, base_rgb: tuple[float, float, float], contrast: float = 0.35) -> np.ndarray:
    """(256, 256, 4) uint8 texture for a table top or a floor: a tinted noise pattern.

    Args:
        base_rgb: mean colour in [0, 1]. contrast: amplitude of the luminance noise.
    """
    rng = np.random.default_rng(seed)
    lum = noise_luminance((256, 256), rng)
    lum = 1.0 + contrast * (lum - lum.mean()) / max(float(lum.std()), 1e-6) / 3
    return rgba(np.asarray(base_rgb)[None, None] * lum[..., None] * 255)


def rgba(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) floats in [0, 255] -> (H, W, 4) uint8 with an opaque alpha channel."""
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    return np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], -1)
