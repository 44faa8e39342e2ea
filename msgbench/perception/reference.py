"""Reference keypoints: chosen once per object on one rendered frame of a demo.

Each object's keypoints are the pixels of its segmentation mask (eroded, on a grid),
described by the backbone and lifted to 3D. They are stored in the coordinates of the
object's *frame* at that moment (the demo's recorded frame pose), so a rigid fit of
those points to where they are seen later is directly the frame's world pose, in the
convention the streams were trained with.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from msgbench.perception.backbones import Backbone
from msgbench.perception.camera import RGBD, entity_ids

POSE_CHECK_TOL = 1e-3  # metres: the re-rendered frame must reproduce the demo's first state


@dataclasses.dataclass
class ObjectReference:
    """One object's reference keypoints.

    Attributes:
        frame: the frame name. actor: the env attribute that was segmented.
        descriptors: (A, M, C) float32 unit descriptors (A variants).
        local: (M, 3) float64 keypoint positions in the frame's coordinates (m).
        uv: (M, 2) their pixels in the reference image.
        radius: (m) the largest distance of a keypoint from the frame's origin.
    """

    frame: str
    actor: str
    descriptors: np.ndarray
    local: np.ndarray
    uv: np.ndarray
    radius: float


def to_local(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> coordinates in the frame ``pose`` (7,) [x, y, z, qw, qx, qy, qz]."""
    rot = Rotation.from_quat(np.asarray(pose[3:], dtype=np.float64), scalar_first=True)
    return rot.inv().apply(np.asarray(points, dtype=np.float64) - pose[:3])


def mask_pixels(mask: np.ndarray, stride: int, erode: int) -> np.ndarray:
    """(M, 2) pixels (x, y) of the eroded mask on a grid of ``stride``."""
    import cv2

    m = mask.astype(np.uint8)
    if erode > 0:
        m = cv2.erode(m, np.ones((2 * erode + 1, 2 * erode + 1), np.uint8))
    grid = np.zeros_like(m)
    grid[::stride, ::stride] = 1
    rows, cols = np.nonzero(m & grid)
    return np.stack([cols, rows], -1).astype(np.float64)


def build_reference(frame: RGBD, obj, *, name: str, actor: str, pose: np.ndarray, backbone: Backbone,
                    stride: int = 3, erode: int = 1, min_keypoints: int = 8) -> ObjectReference:
    """The reference keypoints of one object in a rendered frame.

    Args:
        frame: a frame rendered with segmentation.
        obj: the ManiSkill actor / link whose mask is used.
        name: the frame name. actor: ``obj``'s env attribute.
        pose: (7,) the frame's world pose in this image.

    Raises:
        ValueError: fewer than ``min_keypoints`` keypoints (the object is too small or hidden).
    """
    if frame.segmentation is None:
        raise ValueError("the reference frame must be rendered with segmentation=True")
    mask = np.isin(frame.segmentation, entity_ids(obj))
    uv = mask_pixels(mask, stride, erode)
    world, valid = frame.lift(uv)
    uv, world = uv[valid], world[valid]
    if len(uv) < min_keypoints:
        raise ValueError(
            f"object {actor!r} (frame {name!r}) shows only {len(uv)} keypoints in the reference image "
            f"(need {min_keypoints}): is it in the camera's view?"
        )
    local = to_local(world, pose)
    return ObjectReference(frame=name, actor=actor, descriptors=backbone.describe_reference(frame.rgb, uv),
                           local=local, uv=uv, radius=float(np.linalg.norm(local, axis=1).max()))
