"""The RGB-D camera: its placement, rendering one frame on demand, and lifting pixels to 3D.

The camera is one of the env's ManiSkill sensor cameras (``base_camera`` in every
msgbench task), re-placed and re-sized through ``gym.make``'s ``sensor_configs``. The env
keeps ``obs_mode="state"``, so nothing renders during ``env.step``: :func:`capture` renders
only when a frame source asks (at policy calls), which matters on lavapipe.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np

DEPTH_SCALE = 1e-3  # ManiSkill's depth images are int16 millimetres


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Where the perception camera sits and what it sees.

    Attributes:
        eye: world position (m) of the camera. target: world point (m) it looks at.
        width, height: image size (pixels). fov: vertical field of view (rad).
        uid: the env's sensor camera to re-place.
    """

    eye: tuple[float, float, float] = (0.28, 0.05, 0.4)
    target: tuple[float, float, float] = (-0.03, 0.0, 0.02)
    width: int = 448
    height: int = 448
    fov: float = 0.9
    uid: str = "base_camera"

    def env_kwargs(self) -> dict[str, Any]:
        """``make_env`` overrides: a CPU render backend and this camera (obs stay state-only)."""
        from mani_skill.utils import sapien_utils

        pose = sapien_utils.look_at(list(self.eye), list(self.target))
        raw = pose.raw_pose.reshape(-1, 7)[0].tolist()  # [x, y, z, qw, qx, qy, qz]
        sensor = {"width": self.width, "height": self.height, "fov": self.fov, "pose": raw}
        return {"render_backend": "cpu", "sensor_configs": {self.uid: sensor}}


@dataclasses.dataclass
class RGBD:
    """One rendered frame of one env (B index ``b``).

    Attributes:
        rgb: (H, W, 3) uint8. depth: (H, W) float64 metres, 0 where nothing was hit.
        segmentation: (H, W) int32 per-scene entity ids, or None when not asked for.
        K: (3, 3) OpenCV intrinsics. cam2world: (4, 4) OpenCV camera (x right, y down,
        z forward) to world.
    """

    rgb: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray | None
    K: np.ndarray
    cam2world: np.ndarray

    def lift(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points of pixels.

        Args:
            uv: (N, 2) pixel coordinates (x = column, y = row); pixel (i, j)'s centre is at
                (i + 0.5, j + 0.5) in the intrinsics' convention.

        Returns:
            points (N, 3) float64 world metres, and valid (N,) bool (depth > 0, in image).
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        col = np.clip(np.round(uv[:, 0]).astype(int), 0, self.depth.shape[1] - 1)
        row = np.clip(np.round(uv[:, 1]).astype(int), 0, self.depth.shape[0] - 1)
        z = self.depth[row, col]
        x = (col + 0.5 - self.K[0, 2]) / self.K[0, 0] * z
        y = (row + 0.5 - self.K[1, 2]) / self.K[1, 1] * z
        cam = np.stack([x, y, z], -1)
        inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < self.depth.shape[1]) & (uv[:, 1] < self.depth.shape[0])
        return cam @ self.cam2world[:3, :3].T + self.cam2world[:3, 3], (z > 0) & inside

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 2) pixel coordinates (same convention as :meth:`lift`)."""
        world2cam = np.linalg.inv(self.cam2world)
        cam = np.asarray(points, dtype=np.float64) @ world2cam[:3, :3].T + world2cam[:3, 3]
        uv = cam[:, :2] / cam[:, 2:3] * np.diag(self.K)[:2] + self.K[:2, 2] - 0.5
        return uv


@functools.cache
def warm_renderer():
    """A CPU render system held for the life of the process.

    SAPIEN drops its Vulkan pipelines when its last render system is destroyed, so every
    env made after the previous one was closed would compile its shaders again (about 8 s
    on lavapipe). Holding one render system keeps that to once per process.
    """
    import sapien

    return sapien.render.RenderSystem(sapien.Device("cpu"))


def capture(env, uid: str = "base_camera", *, segmentation: bool = False) -> list[RGBD]:
    """Render the sensor camera ``uid`` now: one :class:`RGBD` per sub-scene (B of them).

    Hidden objects (goal markers) are hidden first, as ManiSkill does for its own sensor
    observations.

    Raises:
        RuntimeError: the env has no camera ``uid`` (it was made without a render backend).
    """
    u = env.unwrapped
    sensors = getattr(u, "_sensors", {})
    if uid not in sensors:
        raise RuntimeError(
            f"the env has no sensor camera {uid!r}; make it with a render backend, e.g. "
            f"make_env(spec, **CameraConfig().env_kwargs())"
        )
    for obj in u._hidden_objects:
        obj.hide_visual()
    u.scene.update_render(update_sensors=True, update_human_render_cameras=False)
    cam = sensors[uid]
    cam.capture()
    obs = cam.get_obs(rgb=True, depth=True, segmentation=segmentation, position=False)
    params = cam.get_params()
    out = []
    for b in range(obs["rgb"].shape[0]):
        extrinsic = np.eye(4)
        extrinsic[:3] = params["extrinsic_cv"][b].cpu().numpy().astype(np.float64)
        out.append(RGBD(
            rgb=obs["rgb"][b].cpu().numpy(),
            depth=obs["depth"][b, ..., 0].cpu().numpy().astype(np.float64) * DEPTH_SCALE,
            segmentation=obs["segmentation"][b, ..., 0].cpu().numpy().astype(np.int32) if segmentation else None,
            K=params["intrinsic_cv"][b].cpu().numpy().astype(np.float64),
            cam2world=np.linalg.inv(extrinsic),
        ))
    return out


def entity_ids(obj) -> list[int]:
    """Segmentation ids of a ManiSkill actor, link or articulation (all sub-scenes)."""
    if hasattr(obj, "links"):
        return [i for link in obj.links for i in entity_ids(link)]
    return [int(getattr(o, "entity", o).per_scene_id) for o in obj._objs]
