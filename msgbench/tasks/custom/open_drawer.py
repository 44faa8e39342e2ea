"""OpenDrawer-v1: pull a drawer out of a small cabinet by its handle bar.

The cabinet is built from boxes: a fixed body open at its front (local -x, facing the
robot at yaw 0) and one prismatic drawer whose link frame sits at the centre of its
horizontal handle bar, so the handle link's pose is the grasp point. Positive joint
travel pulls the drawer out, along the body's local -x.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.envs.utils import randomization
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose

FLIP_Z = [0.0, 0.0, 0.0, 1.0]  # 180 deg about z (wxyz): a joint frame whose +x is the body's -x
X_TO_Z = [np.sqrt(0.5), 0.0, -np.sqrt(0.5), 0.0]  # -90 deg about y: a joint frame whose +x is +z


# ---------------------------------------------------------------------- shared helpers
def material(rgb) -> sapien.render.RenderMaterial:
    return sapien.render.RenderMaterial(base_color=[*rgb, 1.0], roughness=0.6, specular=0.3)


def add_box(link, center, half_size, mat) -> None:
    """A box with matching collision and visual shapes on a link builder."""
    pose = sapien.Pose(p=list(center))
    link.add_box_collision(pose=pose, half_size=list(half_size))
    link.add_box_visual(pose=pose, half_size=list(half_size), material=mat)


def add_vertical_cylinder(link, center, radius, half_length, mat) -> None:
    """A cylinder along z (SAPIEN's cylinders run along x, so rotate about y)."""
    pose = sapien.Pose(p=list(center), q=X_TO_Z)
    link.add_cylinder_collision(pose=pose, radius=radius, half_length=half_length)
    link.add_cylinder_visual(pose=pose, radius=radius, half_length=half_length, material=mat)


def random_table_pose(b: int, center, half_size: float, yaw_range: float) -> Pose:
    """b poses on the table top (z=0): xy uniform in a square about center, yaw in +-yaw_range."""
    xyz = torch.zeros((b, 3))
    xyz[:, :2] = randomization.uniform(-half_size, half_size, size=(b, 2)) + torch.tensor(center)
    yaw = randomization.uniform(-yaw_range, yaw_range, size=(b,))
    q = torch.zeros((b, 4))
    q[:, 0], q[:, 3] = torch.cos(yaw / 2), torch.sin(yaw / 2)
    return Pose.create_from_pq(xyz, q)


class ArticulatedTableEnv(BaseEnv):
    """A Panda at the table edge and one fixed-base articulation with a single joint."""

    SUPPORTED_ROBOTS = ["panda"]
    SUPPORTED_REWARD_MODES = ["sparse", "none"]  # scripted experts need no shaped reward
    HUMAN_CAMERA = ([-0.25, 0.75, 0.65], [0.1, 0.0, 0.1])  # eye, target (m); per env

    def __init__(self, *args, robot_uids="panda", robot_init_qpos_noise=0.02, **kwargs):
        self.robot_init_qpos_noise = robot_init_qpos_noise
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(eye=[0.3, 0, 0.6], target=[-0.1, 0, 0.1])
        return [CameraConfig("base_camera", pose, 128, 128, np.pi / 2, 0.01, 100)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(*self.HUMAN_CAMERA)
        return CameraConfig("render_camera", pose, 512, 512, 1, 0.01, 100)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _load_table(self):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()

    def _place(self, art, env_idx, center, half_size, yaw_range) -> None:
        """Reset the robot and table, put ``art`` at a random table pose with its joint at 0."""
        b = len(env_idx)
        self.table_scene.initialize(env_idx)
        art.set_pose(random_table_pose(b, center, half_size, yaw_range))
        art.set_qpos(torch.zeros((b, 1)))
        art.set_qvel(torch.zeros((b, 1)))

    @property
    def joint_qpos(self) -> torch.Tensor:
        """(B,) the articulation's joint position (metres or radians)."""
        return self.handle_link.joint.qpos.reshape(-1)

    def _get_obs_extra(self, info: dict):
        obs = dict(tcp_pose=self.agent.tcp.pose.raw_pose, joint_qpos=self.joint_qpos[:, None])
        if "state" in self.obs_mode:
            obs.update(
                handle_pose=self.handle_link.pose.raw_pose,
                tcp_to_handle_pos=self.handle_link.pose.p - self.agent.tcp.pose.p,
            )
        return obs


# ---------------------------------------------------------------------- the drawer env
# Cabinet body, local frame: origin on the table under its centre, front face at x = -BODY[0].
BODY = (0.12, 0.15, 0.20)  # half depth, half width, full height (m)
WALL = 0.015
# Handle bar centre in the body frame at q=0: near the top of the drawer front, so a top-down
# grasp's hand clears the cabinet top, and 7 cm proud, so the open gripper's rear finger fits
# between bar and front.
HANDLE = (-BODY[0] - 0.07, 0.0, 0.18)
TRAVEL = 0.20  # drawer joint limit (m)


@register_env("OpenDrawer-v1", max_episode_steps=130)
class OpenDrawerEnv(ArticulatedTableEnv):
    """**Task:** grasp the handle bar of the cabinet's drawer and pull the drawer open.

    **Randomisation:** cabinet xy uniform in a square of half side ``spawn_half_size`` about
    ``spawn_center``; yaw uniform in ``+-yaw_range`` (0 faces the robot).

    **Success:** the drawer is out by at least ``open_fraction`` of its ``TRAVEL``.
    """

    HUMAN_CAMERA = ([-0.2, 0.55, 0.45], [0.2, 0.0, 0.1])  # front left: the drawer face and the arm

    def __init__(
        self,
        *args,
        spawn_center=(0.3, 0.0),
        spawn_half_size=0.05,
        yaw_range=np.pi / 8,
        open_fraction=0.6,
        joint_friction=0.5,
        joint_damping=20.0,
        **kwargs,
    ):
        self.spawn_center = tuple(spawn_center)
        self.spawn_half_size = float(spawn_half_size)
        self.yaw_range = float(yaw_range)
        self.open_fraction = float(open_fraction)
        self.joint_friction = float(joint_friction)
        self.joint_damping = float(joint_damping)
        super().__init__(*args, **kwargs)

    def _build_cabinet(self):
        dx, dy, h = BODY
        wood, front, metal = material([0.55, 0.38, 0.22]), material([0.85, 0.75, 0.55]), material([0.15] * 3)
        builder = self.scene.create_articulation_builder()
        body = builder.create_link_builder(parent=None)
        body.set_name("body")
        add_box(body, (0, 0, WALL / 2), (dx, dy, WALL / 2), wood)  # bottom
        add_box(body, (0, 0, h - WALL / 2), (dx, dy, WALL / 2), wood)  # top
        for s in (-1, 1):  # sides
            add_box(body, (0, s * (dy - WALL / 2), h / 2), (dx, WALL / 2, h / 2 - WALL), wood)
        add_box(body, (dx - WALL / 2, 0, h / 2), (WALL / 2, dy - WALL, h / 2 - WALL), wood)  # back

        # Drawer link frame = handle bar centre; x_b = body-frame x minus HANDLE[0].
        drawer = builder.create_link_builder(body)
        drawer.set_name("drawer")
        hx, _, hz = HANDLE
        gap = 0.003  # clearance to the body, so only the joint constrains the drawer
        inner_y, z0, z1 = dy - WALL - gap, WALL + gap, h - WALL - gap
        depth = 2 * dx - WALL - 2 * gap  # front face to near the back wall
        x_front = -dx - hx  # the drawer's front face
        add_box(drawer, (x_front + WALL / 2, 0, (z0 + z1) / 2 - hz), (WALL / 2, inner_y, (z1 - z0) / 2), front)
        tray_x, tray_hx = x_front + depth / 2, depth / 2
        add_box(drawer, (tray_x, 0, z0 + 0.005 - hz), (tray_hx, inner_y - 0.01, 0.005), front)  # tray floor
        for s in (-1, 1):
            add_box(drawer, (tray_x, s * (inner_y - 0.015), 0.07 - hz), (tray_hx, 0.005, 0.05), front)
        add_box(drawer, (x_front + depth - 0.005, 0, 0.07 - hz), (0.005, inner_y - 0.02, 0.05), front)
        # The handle: a horizontal 2 cm square bar, 12 cm long, on two posts off the front face.
        add_box(drawer, (0, 0, 0), (0.01, 0.06, 0.01), metal)
        for s in (-1, 1):
            add_box(drawer, ((0.01 + x_front) / 2, s * 0.05, 0), ((x_front - 0.01) / 2, 0.008, 0.008), metal)
        drawer.set_joint_name("drawer_joint")
        drawer.set_joint_properties(
            type="prismatic",
            limits=[[0.0, TRAVEL]],
            pose_in_parent=sapien.Pose(p=list(HANDLE), q=FLIP_Z),
            pose_in_child=sapien.Pose(q=FLIP_Z),
            friction=self.joint_friction,
            damping=self.joint_damping,
        )
        builder.initial_pose = sapien.Pose(p=[*self.spawn_center, 0.0])
        cabinet = builder.build(name="cabinet", fix_root_link=True)
        for joint in cabinet.active_joints:  # the builder records friction but does not apply it
            joint.set_friction(self.joint_friction)
            joint.set_drive_properties(0.0, self.joint_damping)
        return cabinet

    def _load_scene(self, options: dict):
        self._load_table()
        self.cabinet = self._build_cabinet()
        self.handle_link = self.cabinet.links_map["drawer"]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            self._place(self.cabinet, env_idx, self.spawn_center, self.spawn_half_size, self.yaw_range)

    def evaluate(self):
        opened = self.joint_qpos / TRAVEL
        return dict(success=opened >= self.open_fraction, open_fraction=opened)
