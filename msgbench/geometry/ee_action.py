"""World EE poses <-> ManiSkill ``pd_ee_pose`` actions.

The absolute ``pd_ee_pose`` action is ``[x, y, z, euler_XYZ(3), gripper]`` in the robot
ROOT frame, with intrinsic XYZ Euler angles (R = Rx Ry Rz), gripper 1 open and -1
closed. Euler angles appear only at this boundary: they sit near +-pi and wrap.
"""

from __future__ import annotations

import roma
import torch

from msgbench.geometry.pose import check_pose, make_pose, to_local, to_world
from msgbench.geometry.quaternion import canonical, wxyz_to_xyzw, xyzw_to_wxyz

EULER_CONVENTION = "XYZ"


def pose_to_ee_action(
    pose_world: torch.Tensor, root_pose: torch.Tensor, gripper: torch.Tensor | None = None
) -> torch.Tensor:
    """World EE target -> ``pd_ee_pose`` action.

    Args:
        pose_world: (..., 7) target TCP pose in world, wxyz.
        root_pose: (..., 7) robot root pose in world, broadcastable.
        gripper: optional (...,) in [-1, 1]; appended as the last column.

    Returns:
        (..., 6) or (..., 7) with the gripper.
    """
    local = to_local(pose_world, root_pose)
    euler = roma.unitquat_to_euler(EULER_CONVENTION, wxyz_to_xyzw(local[..., 3:]))
    out = torch.cat([local[..., :3], euler], dim=-1)
    if gripper is not None:
        out = torch.cat([out, gripper.to(out.dtype).expand(out.shape[:-1]).unsqueeze(-1)], dim=-1)
    return out


def ee_action_to_pose(action: torch.Tensor, root_pose: torch.Tensor) -> torch.Tensor:
    """``pd_ee_pose`` action (..., 6 or 7) -> world TCP pose (..., 7), wxyz, w >= 0."""
    if not isinstance(action, torch.Tensor) or action.ndim == 0 or action.shape[-1] not in (6, 7):
        shape = tuple(action.shape) if isinstance(action, torch.Tensor) else type(action).__name__
        raise ValueError(f"action must have shape (..., 6) or (..., 7), got {shape}")
    root_pose = check_pose(root_pose, "root_pose")
    q = xyzw_to_wxyz(roma.euler_to_unitquat(EULER_CONVENTION, action[..., 3:6]))
    world = to_world(make_pose(action[..., :3], q), root_pose)
    return torch.cat([world[..., :3], canonical(world[..., 3:])], dim=-1)
