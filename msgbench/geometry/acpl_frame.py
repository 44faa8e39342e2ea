"""Frames derived from other poses: the ACPL oriented frame."""

from __future__ import annotations

import torch

from msgbench.geometry.pose import check_pose, make_pose
from msgbench.geometry.quaternion import matrix_to_quat


def acpl_frame(obj_pose: torch.Tensor, ee_pos: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """ACPL's oriented object frame: origin at the object, z = world z, x = the horizontal
    direction from the object to the EE position.

    Args:
        obj_pose: (..., 7) world object pose (its rotation is discarded).
        ee_pos: (..., 3) world EE position (at the skill's start).
        eps: below this horizontal distance (m) x falls back to world x.

    Returns:
        (..., 7) world pose, wxyz.
    """
    obj_pose = check_pose(obj_pose, "obj_pose")
    d = ee_pos - obj_pose[..., :3]
    d = torch.stack([d[..., 0], d[..., 1], torch.zeros_like(d[..., 0])], dim=-1)
    n = d.norm(dim=-1, keepdim=True)
    x = torch.where(n > eps, d / n.clamp_min(eps), torch.tensor([1.0, 0.0, 0.0], dtype=d.dtype, device=d.device))
    z = torch.tensor([0.0, 0.0, 1.0], dtype=d.dtype, device=d.device).expand_as(x)
    y = torch.cross(z, x, dim=-1)
    rot = torch.stack([x, y, z], dim=-1)  # columns are the frame's axes in world
    return make_pose(obj_pose[..., :3], matrix_to_quat(rot))
