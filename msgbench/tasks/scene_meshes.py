"""The scene's geometry for traces and viewers: every body's mesh once, its pose per step.

    scene_meshes(env) -> {body: {"vertices": (V, 3) float32, "faces": (F, 3) int32,
                                 "color": (4,) float32 rgba in [0, 1]}}
    scene_poses(env) -> {body: (7,) float64 world pose [x, y, z, qw, qx, qy, qz]}
    camera_image(env) -> (H, W, 3) uint8

A body is every link of every articulation (``<articulation>/<link>``, e.g.
``panda/panda_link3``) and every actor (``table-workspace``, ``ground``, ``cube``,
``goal_site``, ...) of ONE single-scene CPU env (``physx_cpu``, ``num_envs=1``; a wrapped
env is unwrapped), read after its reset. Vertices are in the body's own frame, so a viewer
places each mesh at the body's pose. Only SAPIEN's own geometry is used:

- **shape**: the body's collision shapes (PhysX boxes, spheres, capsules, cylinders,
  convex and triangle meshes; the Panda's links are convex hulls of about 100 vertices),
  merged into one mesh per body. A collision plane (the ground) becomes a square of side
  ``2 * GROUND_HALF_SIZE``. A body without collision shapes (a goal marker) takes its
  visual shapes, reduced to their convex hull when they have many vertices.
- **colour**: the base colour of the body's largest visual part, times the mean colour of
  its texture if it has one, from SAPIEN's render materials.

An env made with ``render_backend="none"`` (the default of
:func:`msgbench.tasks.env.make_env`) builds no render components, so it has neither visual
shapes nor materials. Then a twin of the same env id and options with a CPU render
backend is built once per process (cached) and read, by body name, for colours and for
the shapes of visual-only bodies; every shape that has collision geometry comes from
``env`` itself.
"""

from __future__ import annotations

import functools
import json
from typing import Any

import numpy as np

GROUND_HALF_SIZE = 1.5  # metres: the square drawn for an infinite ground plane
MAX_VISUAL_VERTICES = 2000  # a visual-only mesh above this is reduced to its convex hull
FALLBACK_COLOR = (0.6, 0.6, 0.6, 1.0)  # a body with no visual material anywhere
SPHERE_SUBDIVISIONS = 2  # icospheres of 162 vertices
CAMERA_SIZE = 192  # pixels (square) of the traced camera images; see camera_env_kwargs


# ------------------------------------------------------------------ bodies
def _check_single(env) -> None:
    n = int(getattr(env.unwrapped, "num_envs", 1))
    if n != 1:
        raise ValueError(f"scene geometry is read from a single-scene env (num_envs=1), got num_envs={n}")


def _bodies(env) -> dict[str, tuple[Any, Any, Any]]:
    """body name -> (ManiSkill object with ``.pose``, physx component or None, sapien entity),
    links first, for sub-scene 0."""
    import sapien.physx as physx

    u = env.unwrapped
    out: dict[str, tuple[Any, Any, Any]] = {}
    for art_name, art in u.scene.articulations.items():
        for link in art.links:
            comp = link._objs[0]
            out[f"{art_name}/{link.name}"] = (link, comp, comp.entity)
    for name, actor in u.scene.actors.items():
        entity = actor._objs[0]
        out[name] = (actor, entity.find_component_by_type(physx.PhysxRigidBaseComponent), entity)
    return out


def _placed(mesh, pose):
    mesh.apply_transform(pose.to_transformation_matrix())
    return mesh


def _collision_meshes(comp) -> list:
    """trimesh meshes of a physx component's collision shapes, in the body's frame."""
    import sapien.physx as physx
    import trimesh

    out = []
    for shape in comp.get_collision_shapes() if comp is not None else []:
        if isinstance(shape, physx.PhysxCollisionShapePlane):  # a PhysX plane's normal is its local x
            h = GROUND_HALF_SIZE
            mesh = trimesh.Trimesh(vertices=[[0, -h, -h], [0, h, -h], [0, h, h], [0, -h, h]],
                                   faces=[[0, 1, 2], [0, 2, 3]], process=False)
        elif isinstance(shape, physx.PhysxCollisionShapeBox):
            mesh = trimesh.creation.box(extents=2 * np.asarray(shape.half_size))
        elif isinstance(shape, physx.PhysxCollisionShapeSphere):
            mesh = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=shape.radius)
        elif isinstance(shape, (physx.PhysxCollisionShapeCapsule, physx.PhysxCollisionShapeCylinder)):
            if isinstance(shape, physx.PhysxCollisionShapeCapsule):
                mesh = trimesh.creation.capsule(height=2 * shape.half_length, radius=shape.radius, count=[12, 12])
            else:
                mesh = trimesh.creation.cylinder(radius=shape.radius, height=2 * shape.half_length, sections=16)
            # trimesh builds along z; PhysX capsules and SAPIEN cylinders lie along x
            mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
        elif isinstance(shape, (physx.PhysxCollisionShapeConvexMesh, physx.PhysxCollisionShapeTriangleMesh)):
            mesh = trimesh.Trimesh(vertices=np.asarray(shape.vertices) * np.asarray(shape.scale),
                                   faces=np.asarray(shape.get_triangles()), process=False)
        else:
            raise TypeError(f"unknown collision shape {type(shape).__name__}")
        out.append(_placed(mesh, shape.get_local_pose()))
    return out


# ------------------------------------------------------------------ visual shapes
def _texture_mean(texture) -> np.ndarray:
    """Mean rgb in [0, 1] of a render texture (white if it cannot be read)."""
    try:
        pixels = np.asarray(texture.download())
    except Exception:  # an unreadable texture: leave the base colour as it is
        return np.ones(3)
    pixels = pixels[..., :3].astype(np.float64)
    return pixels.reshape(-1, 3).mean(0) / (255.0 if pixels.max() > 1.0 else 1.0)


def _part_colour(material) -> np.ndarray:
    colour = np.asarray(material.base_color, dtype=np.float64)[:4].copy()
    texture = material.base_color_texture or material.diffuse_texture
    if texture is not None:
        colour[:3] *= _texture_mean(texture)
    return colour


def _visual(entity) -> tuple[np.ndarray | None, list]:
    """(colour of the largest visual part or None, the visual meshes in the body's frame)."""
    import sapien.render
    import trimesh

    body = entity.find_component_by_type(sapien.render.RenderBodyComponent) if entity is not None else None
    if body is None:
        return None, []
    parts: list[tuple[float, np.ndarray]] = []
    meshes = []
    for shape in body.render_shapes:
        kind = type(shape).__name__
        if kind == "RenderShapeTriangleMesh":
            for part in shape.parts:
                mesh = trimesh.Trimesh(vertices=np.asarray(part.vertices) * np.asarray(shape.scale),
                                       faces=np.asarray(part.triangles), process=False)
                parts.append((float(mesh.area), _part_colour(part.material)))
                meshes.append(_placed(mesh, shape.local_pose))
            continue
        if kind == "RenderShapeBox":
            mesh = trimesh.creation.box(extents=2 * np.asarray(shape.half_size))
        elif kind == "RenderShapeSphere":
            mesh = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=shape.radius)
        elif kind in ("RenderShapeCapsule", "RenderShapeCylinder"):
            mesh = (trimesh.creation.capsule(height=2 * shape.half_length, radius=shape.radius, count=[12, 12])
                    if kind == "RenderShapeCapsule" else
                    trimesh.creation.cylinder(radius=shape.radius, height=2 * shape.half_length, sections=16))
            mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
        else:  # planes and anything else: colour only
            parts.append((0.0, _part_colour(shape.material)))
            continue
        parts.append((float(mesh.area), _part_colour(shape.material)))
        meshes.append(_placed(mesh, shape.local_pose))
    colour = max(parts, key=lambda p: p[0])[1] if parts else None
    return colour, meshes


def _has_render_bodies(env) -> bool:
    import sapien.render

    return any(e is not None and e.find_component_by_type(sapien.render.RenderBodyComponent) is not None
               for _, _, e in _bodies(env).values())


@functools.lru_cache(maxsize=8)
def _twin_visuals(env_id: str, kwargs_json: str) -> dict[str, tuple[np.ndarray | None, list]]:
    """body name -> (colour, visual meshes) of a render-capable twin of an env (built once)."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers ManiSkill's envs)

    import msgbench.tasks.custom  # noqa: F401  (registers msgbench's own envs)

    kwargs = dict(json.loads(kwargs_json), render_backend="cpu", obs_mode="state", num_envs=1)
    twin = gym.make(env_id, **kwargs)
    try:
        twin.reset(seed=0)
        return {name: _visual(entity) for name, (_, _, entity) in _bodies(twin).items()}
    finally:
        twin.close()


def _visuals(env) -> dict[str, tuple[np.ndarray | None, list]]:
    if _has_render_bodies(env):
        return {name: _visual(entity) for name, (_, _, entity) in _bodies(env).items()}
    spec = env.unwrapped.spec
    if spec is None:
        return {}
    kwargs = {k: v for k, v in (spec.kwargs or {}).items() if _jsonable(v)}
    try:
        return _twin_visuals(spec.id, json.dumps(kwargs, sort_keys=True))
    except Exception as err:  # colours are not worth an episode: grey bodies, and say why
        import warnings

        warnings.warn(f"scene colours: the render-capable twin of {spec.id} failed ({err!r}); bodies are "
                      "drawn grey and visual-only markers are left out", RuntimeWarning, stacklevel=2)
        return {}


def _jsonable(v) -> bool:
    try:
        json.dumps(v)
        return True
    except TypeError:
        return False


def _merge(meshes: list) -> tuple[np.ndarray, np.ndarray]:
    vs, fs, n = [], [], 0
    for m in meshes:
        vs.append(np.asarray(m.vertices, dtype=np.float64))
        fs.append(np.asarray(m.faces, dtype=np.int64) + n)
        n += len(m.vertices)
    return np.concatenate(vs), np.concatenate(fs)


# ------------------------------------------------------------------ what the rollout and the traces read
def scene_meshes(env) -> dict[str, dict[str, np.ndarray]]:
    """Every body's mesh in its own frame, with its colour (see the module docstring).

    Args:
        env: one single-scene CPU env, after its reset (wrapped or not).

    Returns:
        body name -> {"vertices": (V, 3) float32 metres, body frame; "faces": (F, 3)
        int32 vertex indices; "color": (4,) float32 rgba in [0, 1]}. Bodies without any
        geometry (the TCP's frame link) are left out.
    """
    import trimesh

    _check_single(env)
    visuals = _visuals(env)
    out: dict[str, dict[str, np.ndarray]] = {}
    for name, (_, comp, _) in _bodies(env).items():
        colour, visual_meshes = visuals.get(name, (None, []))
        meshes = _collision_meshes(comp)
        if not meshes and visual_meshes:  # a visual-only body (a goal marker)
            meshes = visual_meshes
            if sum(len(m.vertices) for m in meshes) > MAX_VISUAL_VERTICES:
                v, _ = _merge(meshes)
                meshes = [trimesh.convex.convex_hull(v)]
        if not meshes:
            continue
        vertices, faces = _merge(meshes)
        out[name] = {"vertices": vertices.astype(np.float32), "faces": faces.astype(np.int32),
                     "color": np.clip(np.asarray(colour if colour is not None else FALLBACK_COLOR,
                                                 dtype=np.float32), 0.0, 1.0)}
    return out


def scene_poses(env, names=None) -> dict[str, np.ndarray]:
    """World poses now, body name -> (7,) float64 ``[x, y, z, qw, qx, qy, qz]`` (wxyz, metres).

    Args:
        env: the env of :func:`scene_meshes`.
        names: the bodies to read (default: every body, also those without geometry).
    """
    _check_single(env)
    bodies = _bodies(env)
    names = list(bodies) if names is None else list(names)
    out = {}
    for name in names:
        raw = bodies[name][0].pose.raw_pose
        out[name] = np.asarray(raw.detach().cpu().double().numpy() if hasattr(raw, "detach") else raw,
                               dtype=np.float64).reshape(-1, 7)[0].copy()
    return out


def camera_env_kwargs(size: int = CAMERA_SIZE) -> dict[str, Any]:
    """``make_env(spec, render=True, **camera_env_kwargs())``: the env kwargs of the traced
    camera, ManiSkill's own human-render camera of the task at ``size`` x ``size`` pixels."""
    return {"human_render_camera_configs": {"width": int(size), "height": int(size)}}


def camera_image(env) -> np.ndarray:
    """(H, W, 3) uint8 RGB of the task's human-render camera (ManiSkill's ``render()``
    view of the scene), for an env made with a render backend
    (``make_env(spec, render=True, **camera_env_kwargs())``)."""
    _check_single(env)
    u = env.unwrapped
    if not getattr(u, "_human_render_cameras", None):
        raise RuntimeError("camera_image needs an env with a render backend and a human-render camera: "
                           "make_env(spec, render=True, **camera_env_kwargs())")
    img = u.render_rgb_array()
    img = img.detach().cpu().numpy() if hasattr(img, "detach") else np.asarray(img)
    img = img.reshape(-1, *img.shape[-3:])[0]
    return np.ascontiguousarray(img[..., :3]).astype(np.uint8)
