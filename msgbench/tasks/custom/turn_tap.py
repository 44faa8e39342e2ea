"""TurnTap-v1: turn a tap's lever about its vertical spindle.

The tap is a fixed base (foot plate and pillar) and one revolute lever on top. The lever
link's frame sits at the grasp point, ``LEVER_RADIUS`` from the spindle axis, pointing at
the robot (local -x) at q=0; positive angles turn it counter-clockwise seen from above.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env

from msgbench.tasks.custom.open_drawer import X_TO_Z, ArticulatedTableEnv, add_box, add_vertical_cylinder, material

LEVER_RADIUS = 0.12  # spindle axis to grasp point (m)
SPINDLE_Z = 0.10  # lever height (m): below the rest TCP (z 0.13..0.19), so the start pose clears it
MAX_ANGLE = np.pi / 2  # joint limit (rad)


@register_env("TurnTap-v1", max_episode_steps=120)
class TurnTapEnv(ArticulatedTableEnv):
    """**Task:** grasp the tap's lever near its end and turn it about the spindle.

    **Randomisation:** tap xy uniform in a square of half side ``spawn_half_size`` about
    ``spawn_center``; yaw uniform in ``+-yaw_range`` (0: lever points at the robot).

    **Success:** the lever is turned by at least ``success_angle`` radians.
    """

    HUMAN_CAMERA = ([-0.25, 0.6, 0.45], [0.0, 0.08, 0.08])

    def __init__(
        self,
        *args,
        spawn_center=(0.05, 0.12),
        spawn_half_size=0.05,
        yaw_range=np.pi / 8,
        success_angle=np.pi / 3,
        joint_friction=0.5,
        joint_damping=2.0,
        **kwargs,
    ):
        self.spawn_center = tuple(spawn_center)
        self.spawn_half_size = float(spawn_half_size)
        self.yaw_range = float(yaw_range)
        self.success_angle = float(success_angle)
        self.joint_friction = float(joint_friction)
        self.joint_damping = float(joint_damping)
        super().__init__(*args, **kwargs)

    def _build_tap(self):
        steel, red = material([0.6, 0.62, 0.65]), material([0.8, 0.1, 0.1])
        builder = self.scene.create_articulation_builder()
        base = builder.create_link_builder(parent=None)
        base.set_name("base")
        add_box(base, (0, 0, 0.01), (0.05, 0.05, 0.01), steel)  # foot plate
        pillar_top = SPINDLE_Z - 0.015  # 5 mm below the lever's hub
        add_vertical_cylinder(base, (0, 0, 0.02 + (pillar_top - 0.02) / 2), 0.02, (pillar_top - 0.02) / 2, steel)

        # Lever link frame = grasp point; the spindle is at local +x, LEVER_RADIUS away.
        lever = builder.create_link_builder(base)
        lever.set_name("lever")
        add_vertical_cylinder(lever, (LEVER_RADIUS, 0, 0), 0.02, 0.01, steel)  # hub
        # the bar: 2 cm square, from 2 cm past the grasp point to the hub
        add_box(lever, ((LEVER_RADIUS - 0.02) / 2, 0, 0), ((LEVER_RADIUS + 0.02) / 2, 0.01, 0.01), red)
        lever.set_joint_name("lever_joint")
        lever.set_joint_properties(
            type="revolute",
            limits=[[0.0, MAX_ANGLE]],
            pose_in_parent=sapien.Pose(p=[0, 0, SPINDLE_Z], q=X_TO_Z),  # joint axis (its +x) = +z
            pose_in_child=sapien.Pose(p=[LEVER_RADIUS, 0, 0], q=X_TO_Z),
            friction=self.joint_friction,
            damping=self.joint_damping,
        )
        builder.initial_pose = sapien.Pose(p=[*self.spawn_center, 0.0])
        tap = builder.build(name="tap", fix_root_link=True)
        for joint in tap.active_joints:  # the builder records friction but does not apply it
            joint.set_friction(self.joint_friction)
            joint.set_drive_properties(0.0, self.joint_damping)
        return tap

    def _load_scene(self, options: dict):
        self._load_table()
        self.tap = self._build_tap()
        self.handle_link = self.tap.links_map["lever"]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            self._place(self.tap, env_idx, self.spawn_center, self.spawn_half_size, self.yaw_range)

    def evaluate(self):
        angle = self.joint_qpos
        return dict(success=angle >= self.success_angle, angle=angle)
