"""Shared pieces of the scripted experts: grasp poses from oriented bounding boxes.

ManiSkill's OBB grasp utility lives beside its motion planners; that module does not
import mplib (which segfaults under numpy 2), so importing it here is safe.
"""

from __future__ import annotations

import numpy as np
import torch

import msgbench.geometry as g
from msgbench.tasks.motion import DTYPE, Motion

FINGER_LENGTH = 0.025  # metres, Panda


def sapien_to_tensor(pose) -> torch.Tensor:
    """A sapien.Pose -> (1, 7) float64 wxyz."""
    return torch.tensor(np.concatenate([pose.p, pose.q]), dtype=DTYPE).reshape(1, 7)


def grasp_pose(
    m: Motion,
    obj,
    approaching=(0.0, 0.0, -1.0),
    depth: float = FINGER_LENGTH,
    center=None,
) -> torch.Tensor:
    """A top-down (by default) grasp of an actor, as ManiSkill's planner solutions build it.

    Args:
        m: the Motion (its TCP orientation picks the closing direction among symmetric ones).
        obj: the ManiSkill actor to grasp.
        approaching: world direction the gripper approaches along.
        depth: finger depth along ``approaching``.
        center: world grasp point (3,); the actor's origin by default.

    Returns:
        (1, 7) world TCP pose, wxyz.
    """
    from mani_skill.examples.motionplanning.base_motionplanner.utils import (
        compute_grasp_info_by_obb,
        get_actor_obb,
    )

    approaching = np.asarray(approaching, dtype=np.float64)
    target_closing = m.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
    info = compute_grasp_info_by_obb(
        get_actor_obb(obj), approaching=approaching, target_closing=target_closing, depth=depth
    )
    point = obj.pose.sp.p if center is None else np.asarray(center)
    return sapien_to_tensor(m.agent.build_grasp_pose(approaching, info["closing"], point))


def carry_target(m: Motion, obj: str, obj_target: torch.Tensor) -> torch.Tensor:
    """The TCP target that moves the grasped object ``obj`` from where it is now to
    ``obj_target`` (1, 7) world: the world correction applied to the commanded TCP."""
    delta = g.compose(obj_target, g.inverse(m.pose(obj)))
    return g.compose(delta, m.target)


def raised(pose: torch.Tensor, z: float) -> torch.Tensor:
    """``pose`` (1, 7) moved by ``z`` metres along world z."""
    out = pose.clone()
    out[:, 2] += z
    return out
