"""Frame errors for reports: position in cm, rotation in degrees up to a symmetry group."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

#: Symmetry groups by name: scipy's point groups ("C1", "C4", "D2", "O" for a cube, ...).
CUBE = "O"
ASYMMETRIC = "C1"


def symmetry_group(symmetry: str | Rotation | None) -> Rotation:
    """The object-frame rotations that leave the object unchanged.

    Args:
        symmetry: None or "C1" (no symmetry), a scipy group name ("Cn", "Dn" about the
            object's z axis, "T", "O" (a cube's 24 rotations), "I"), or a Rotation stack.
    """
    if symmetry is None:
        return Rotation.identity(1)
    if isinstance(symmetry, Rotation):
        return symmetry if not symmetry.single else Rotation.concatenate([symmetry])
    return Rotation.create_group(symmetry, axis="Z")


def frame_error(est: np.ndarray, gt: np.ndarray,
                symmetry: str | Rotation | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Position and rotation error of estimated frames.

    The rotation error is the smallest geodesic angle between the estimate and the ground
    truth composed with any symmetry ``S`` of the object, ``angle(R_gt S)^-1 R_est``
    (a symmetry acts in the object's own frame).

    Args:
        est, gt: (..., 7) poses [x, y, z, qw, qx, qy, qz], metres.
        symmetry: see :func:`symmetry_group`.

    Returns:
        position error (...,) in cm and rotation error (...,) in degrees, in [0, 180].
    """
    est, gt = np.asarray(est, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    shape = np.broadcast_shapes(est.shape, gt.shape)[:-1]
    est, gt = np.broadcast_to(est, shape + (7,)).reshape(-1, 7), np.broadcast_to(gt, shape + (7,)).reshape(-1, 7)
    pos_cm = 100.0 * np.linalg.norm(est[:, :3] - gt[:, :3], axis=-1)
    r_est = Rotation.from_quat(est[:, 3:], scalar_first=True)
    r_gt = Rotation.from_quat(gt[:, 3:], scalar_first=True)
    group = symmetry_group(symmetry)
    delta = (r_gt.inv() * r_est).as_quat(scalar_first=True)  # (N, 4) wxyz
    sym = group.as_quat(scalar_first=True)  # (S, 4)
    # angle(S^-1 delta) = 2 acos |<q_S, q_delta>|, clamped against rounding
    dots = np.clip(np.abs(delta @ sym.T), 0.0, 1.0).max(-1)
    rot_deg = np.degrees(2.0 * np.arccos(dots))
    return pos_cm.reshape(shape), rot_deg.reshape(shape)
