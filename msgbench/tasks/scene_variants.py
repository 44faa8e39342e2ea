"""Scene variants for perception and transfer studies, built into a copy of a task's env.

Each option is off by default, so a default env is ManiSkill's own scene:

- ``textured``: the study's objects get :func:`~msgbench.tasks.textures.object_texture`
  textures (one per render shape), so keypoints can find them and tell their faces apart.
- ``instance`` k >= 1: a held-out object instance. Its colours are shifted by a hue drawn
  from k, its texture pattern is re-drawn for even k, and every single-box object of the
  task (the cubes) becomes a cuboid, its x and y half-sizes scaled by factors drawn in
  [0.8, 1.25] (z is kept, so the task's own placement and success checks still hold).
- ``clutter`` n: n textured distractors (boxes, cylinders, spheres) on the table, placed
  after every reset at least 8 cm from each task object.
- ``environment`` k >= 1: a table texture, a floor (background) texture and lighting
  (ambient level, light direction and colour) drawn from k.

The physics of the task's objects changes only under ``instance`` (the cuboids).
"""

from __future__ import annotations

import contextlib
import dataclasses

import numpy as np

from msgbench.tasks.textures import object_texture, seed_of, surface_texture

CLUTTER_CLEARANCE = 0.08  # metres from each task object (xy) to a distractor
CLUTTER_REGION = ((-0.2, 0.15), (-0.25, 0.25))  # x and y ranges (m) where distractors go


@dataclasses.dataclass(frozen=True)
class SceneOptions:
    """What a scene variant changes (see the module docstring).

    Attributes:
        objects: env attributes of the study's objects (a task's ``TaskSpec.objects``).
    """

    objects: tuple[str, ...]
    textured: bool = False
    instance: int = 0
    clutter: int = 0
    environment: int = 0


@dataclasses.dataclass(frozen=True)
class InstanceDraw:
    """The appearance and shape of object instance k (k = 0: the demos' instance)."""

    hue_shift: float
    new_pattern: bool
    xy_scale: tuple[float, float]

    @classmethod
    def of(cls, k: int) -> InstanceDraw:
        if k == 0:
            return cls(0.0, False, (1.0, 1.0))
        rng = np.random.default_rng(seed_of("instance", k))
        return cls(float(rng.uniform(0.15, 0.85)), k % 2 == 0, tuple(float(f) for f in rng.uniform(0.8, 1.25, 2)))


def render_bodies(obj) -> list:
    """The SAPIEN render body components of a ManiSkill actor, link or articulation."""
    import sapien.render

    if hasattr(obj, "links"):  # an articulation
        return [b for link in obj.links for b in render_bodies(link)]
    out = []
    for o in obj._objs:
        entity = getattr(o, "entity", o)  # a link component -> its entity
        body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
        if body is not None:
            out.append(body)
    return out


def paint(obj, textures) -> None:
    """Give every render shape of ``obj`` a texture: ``textures(i)`` for shape i."""
    import sapien.render

    for body in render_bodies(obj):
        for i, shape in enumerate(body.render_shapes):
            tex = sapien.render.RenderTexture2D(textures(i), "R8G8B8A8Unorm")
            for part in shape.parts:
                part.material.base_color = [1.0, 1.0, 1.0, 1.0]
                part.material.base_color_texture = tex


def shift_hue(obj, hue_shift: float) -> None:
    """Rotate the hue of the base colour of every render shape of ``obj``."""
    import colorsys

    for body in render_bodies(obj):
        for shape in body.render_shapes:
            for part in shape.parts:
                r, g, b, a = part.material.base_color
                h, s, v = colorsys.rgb_to_hsv(r, g, b)
                part.material.base_color = [*colorsys.hsv_to_rgb((h + hue_shift) % 1.0, s, v), a]


@contextlib.contextmanager
def cuboids(xy_scale: tuple[float, float]):
    """While active, every actor built from exactly one box (collision and visual) is
    built as a cuboid with its x and y half-sizes scaled by ``xy_scale``."""
    from mani_skill.utils.building.actor_builder import ActorBuilder

    original = ActorBuilder.build
    factor = np.array([xy_scale[0], xy_scale[1], 1.0])

    def build(self, name):
        records = list(self.collision_records) + list(self.visual_records)
        if (len(self.collision_records) == 1 and len(self.visual_records) == 1
                and all(r.type == "box" for r in records)):
            for r in records:
                r.scale = tuple(np.asarray(r.scale, dtype=float) * factor)
        return original(self, name)

    ActorBuilder.build = build
    try:
        yield
    finally:
        ActorBuilder.build = original


def build_clutter(scene, n: int) -> list:
    """n dynamic distractors of random primitive shape, size and texture, parked off the table."""
    import sapien

    out = []
    for i in range(n):
        rng = np.random.default_rng(seed_of("clutter", i))
        builder = scene.create_actor_builder()
        kind = ("box", "cylinder", "sphere")[i % 3]
        size = float(rng.uniform(0.015, 0.03))
        material = sapien.render.RenderMaterial(base_color=[1, 1, 1, 1])
        if kind == "box":
            half = rng.uniform(0.012, 0.03, 3)
            builder.add_box_collision(half_size=half)
            builder.add_box_visual(half_size=half, material=material)
            height = float(half[2])
        elif kind == "cylinder":  # SAPIEN's cylinder axis is x: lay it on its side
            builder.add_cylinder_collision(radius=size, half_length=1.5 * size)
            builder.add_cylinder_visual(radius=size, half_length=1.5 * size, material=material)
            height = size
        else:
            builder.add_sphere_collision(radius=size)
            builder.add_sphere_visual(radius=size, material=material)
            height = size
        builder.initial_pose = sapien.Pose(p=[1.0 + 0.2 * i, 2.0, height])
        actor = builder.build_dynamic(name=f"clutter_{i}")
        paint(actor, lambda k, i=i: object_texture(seed_of("clutter", i, k), i + k))
        out.append((actor, height))
    return out


def place_clutter(env, clutter: list, avoid: tuple[str, ...], env_idx) -> None:
    """Put each distractor at a free random table spot, seeded by the episode seed."""
    import torch
    from mani_skill.utils.structs.pose import Pose

    taken = [getattr(env, name).pose.p[:, :2].cpu().numpy() for name in avoid if hasattr(env, name)]
    poses = np.zeros((len(env_idx), len(clutter), 7))
    for row, b in enumerate(np.asarray(env_idx.cpu())):
        rng = np.random.default_rng(seed_of("clutter_place", int(np.atleast_1d(env._episode_seed)[b])))
        used = [t[b] for t in taken]
        for j, (_, height) in enumerate(clutter):
            xy = None
            for _ in range(200):
                cand = np.array([rng.uniform(*CLUTTER_REGION[0]), rng.uniform(*CLUTTER_REGION[1])])
                if all(np.linalg.norm(cand - u) >= CLUTTER_CLEARANCE for u in used):
                    xy = cand
                    break
            if xy is None:  # no free spot: park it off the table
                xy = np.array([1.0 + 0.2 * j, 2.0])
            used.append(xy)
            yaw = rng.uniform(-np.pi, np.pi)
            poses[row, j] = [xy[0], xy[1], height, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    for j, (actor, _) in enumerate(clutter):
        p = torch.as_tensor(poses[:, j], dtype=torch.float32, device=env.device)
        actor.set_pose(Pose.create_from_pq(p[:, :3], p[:, 3:]))
        actor.set_linear_velocity(torch.zeros((len(env_idx), 3), device=env.device))
        actor.set_angular_velocity(torch.zeros((len(env_idx), 3), device=env.device))


def environment_draw(k: int) -> dict:
    """Table and floor colours, ambient light and the key light of environment k >= 1."""
    rng = np.random.default_rng(seed_of("environment", k))
    azimuth, elevation = rng.uniform(-np.pi, np.pi), rng.uniform(0.5, 1.4)
    direction = -np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    tint = rng.uniform(0.75, 1.0, 3)
    return {
        "table_rgb": tuple(rng.uniform(0.2, 0.9, 3)), "floor_rgb": tuple(rng.uniform(0.1, 0.9, 3)),
        "table_seed": seed_of("table", k), "floor_seed": seed_of("floor", k),
        "ambient": float(rng.uniform(0.15, 0.45)), "light_dir": direction.tolist(),
        "light_rgb": (tint * rng.uniform(0.6, 1.3)).tolist(), "fill": float(rng.uniform(0.2, 1.0)),
    }


def apply_environment(env, draw: dict) -> None:
    """Retexture the table and the floor (the background) of a built scene."""
    actors = env.scene.actors
    if "table-workspace" in actors:
        paint(actors["table-workspace"], lambda i: surface_texture(draw["table_seed"] + i, draw["table_rgb"]))
    if "ground" in actors:
        paint(actors["ground"], lambda i: surface_texture(draw["floor_seed"] + i, draw["floor_rgb"], 0.6))


def light(env, draw: dict) -> None:
    """Environment k's lighting in place of the task's default."""
    env.scene.set_ambient_light([draw["ambient"]] * 3)
    env.scene.add_directional_light(draw["light_dir"], draw["light_rgb"], shadow=env.enable_shadow,
                                    shadow_scale=5, shadow_map_size=2048)
    env.scene.add_directional_light([0, 0, -1], [draw["fill"]] * 3)


_VARIANTS: dict[tuple[str, SceneOptions], str] = {}


def scene_env_id(env_id: str, options: SceneOptions) -> str:
    """A registered copy of ``env_id`` that builds the scene variant ``options``."""
    key = (env_id, options)
    if key in _VARIANTS:
        return _VARIANTS[key]
    from mani_skill.utils.registration import REGISTERED_ENVS, register_env

    base = REGISTERED_ENVS[env_id]
    cls = base.cls
    draw = InstanceDraw.of(options.instance)
    env_draw = environment_draw(options.environment) if options.environment else None

    class SceneVariant(cls):
        def _load_scene(self, scene_options):
            with cuboids(draw.xy_scale) if options.instance else contextlib.nullcontext():
                super()._load_scene(scene_options)
            for index, name in enumerate(options.objects):
                obj = getattr(self, name, None)
                if obj is None or obj in self._hidden_objects:
                    continue
                if options.textured:
                    pattern = seed_of(name, "pattern", options.instance) if draw.new_pattern else None
                    paint(obj, lambda i, name=name, index=index, pattern=pattern: object_texture(
                        seed_of(name, i), index + i, draw.hue_shift, None if pattern is None else pattern + i))
                elif options.instance:
                    shift_hue(obj, draw.hue_shift)
            self._msgbench_clutter = build_clutter(self.scene, options.clutter)
            if env_draw is not None:
                apply_environment(self, env_draw)

        def _load_lighting(self, scene_options):
            if env_draw is None:
                super()._load_lighting(scene_options)
            else:
                light(self, env_draw)

        def _initialize_episode(self, env_idx, scene_options):
            super()._initialize_episode(env_idx, scene_options)
            if self._msgbench_clutter:
                place_clutter(self, self._msgbench_clutter, options.objects, env_idx)

    SceneVariant.__name__ = f"{cls.__name__}Scene"
    name, version = env_id.rsplit("-", 1)
    tag = f"{seed_of(options):08x}"
    new_id = f"{name}-msgbench-scene{tag}-{version}"
    register_env(new_id, max_episode_steps=base.max_episode_steps)(SceneVariant)
    _VARIANTS[key] = new_id
    return new_id
