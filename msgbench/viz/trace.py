"""Episode traces: one compact ``.npz`` per episode, the file the viewer and the schedule
plots read (never a model). :func:`msgbench.viz.record.record_episode` writes it next to
the episode's ``.rrd``.

Arrays, with S steps, C policy calls, T = T_p chunk elements, F = the most streams of any
call, K = the most particles; poses are world frame ``[x, y, z, qw, qx, qy, qz]`` (wxyz,
metres); NaN marks what a call did not have (fewer streams, no particles):

- ``trajectory`` (S+1, 7) executed TCP poses; ``objects`` name -> (S+1, 7) frame poses.
- ``gripper`` (S,), ``skill`` (S,) int, ``step_progress`` (S,) composed progress of each
  executed element (NaN when the chunks were not recorded).
- ``calls`` (C,) step of each call, ``call_skill`` (C,), ``n_exec`` (C,) executed elements.
- ``composed`` (C, T, 7), ``composed_gripper`` (C, T), ``progress`` (C, T): each call's chunk.
- ``n_streams`` (C,) streams of the call (1 for a stream passed straight through).
- ``weights`` (C, F, 7) over ``[x, y, z, rx, ry, rz, gripper]`` at the last executed
  element (a lone stream has weight 1); ``stream_samples`` (C, F, T, 7) each stream's own
  world sample; ``particles`` (C, F, K, T, 7) or None.
- ``meta``: task, seed, success, steps, wall_time, skill_timeouts, skill names, stream
  labels per skill, and the caller's own keys (composer, weighting, ...).

Optional, when the rollout recorded them (``RolloutConfig(record_scene=True)``,
``record_camera=True``):

- ``scene_meshes``: body name (``panda/panda_link3``, ``cube``, ``table-workspace``, ...)
  -> {"vertices" (V, 3) float32 in the body's frame, "faces" (F, 3) int32, "color" (4,)
  float32 rgba}, once per episode (see :mod:`msgbench.tasks.scene_meshes`).
- ``scene_poses``: body name -> (S+1, 7) world poses (stored as float32).
- ``camera``: (S+1, H, W, 3) uint8 images (stored as JPEG files: ``camera_jpeg``, the
  bytes, and ``camera_offsets`` (S+2,), where each file starts and ends).

On disk the meshes are packed: ``scene_vertices`` (sum V, 3), ``scene_faces`` (sum F, 3)
(indices within each body), ``scene_counts`` (N, 2) vertices and faces per body,
``scene_colors`` (N, 4), ``scene_pose_array`` (N, S+1, 7), with the body names in
``meta["scene_bodies"]``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from msgbench.atomic import atomic_file

if TYPE_CHECKING:  # traces are read without torch; only this annotation names the policy's class
    from msgbench.policy.api import Diagnostics

TRACE_VERSION = 1
CAMERA_JPEG_QUALITY = 85
TRACE_SUFFIX = ".npz"
GROUPS = ("position", "rotation", "gripper")
_GROUP_DIMS = (slice(0, 3), slice(3, 6), slice(6, 7))
_ARRAYS = ("trajectory", "gripper", "skill", "step_progress", "calls", "call_skill", "n_exec", "composed",
           "composed_gripper", "progress", "n_streams", "weights", "stream_samples")


def _np(x) -> np.ndarray:
    """A float64 numpy copy of a tensor or array."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


@dataclasses.dataclass
class EpisodeTrace:
    """One episode's trace; the module docstring gives every array's shape."""

    meta: dict[str, Any]
    trajectory: np.ndarray
    gripper: np.ndarray
    skill: np.ndarray
    step_progress: np.ndarray
    objects: dict[str, np.ndarray]
    calls: np.ndarray
    call_skill: np.ndarray
    n_exec: np.ndarray
    composed: np.ndarray
    composed_gripper: np.ndarray
    progress: np.ndarray
    n_streams: np.ndarray
    weights: np.ndarray
    stream_samples: np.ndarray
    particles: np.ndarray | None = None
    scene_meshes: dict[str, dict[str, np.ndarray]] | None = None
    scene_poses: dict[str, np.ndarray] | None = None
    camera: np.ndarray | None = None

    @property
    def steps(self) -> int:
        return len(self.gripper)

    @property
    def skill_names(self) -> list[str]:
        return list(self.meta["skills"])

    def labels(self, skill: int) -> list[str]:
        """The stream labels of ``skill``, source first."""
        return list(self.meta["streams"][skill])

    def call_at(self, step: int) -> int:
        """Index of the call whose chunk is executed at ``step`` (the last call for step S)."""
        return int(np.clip(np.searchsorted(self.calls, step, side="right") - 1, 0, len(self.calls) - 1))

    def group_weights(self) -> np.ndarray:
        """(C, F, 3) weights per group (position, rotation, gripper): the mean over each
        group's dimensions, so every group sums to 1 over the streams of a call."""
        return np.stack([self.weights[..., d].mean(-1) for d in _GROUP_DIMS], -1)

    def weight_progress(self) -> np.ndarray:
        """(C,) composed progress at the element the weights belong to (the last executed)."""
        idx = np.clip(self.n_exec - 1, 0, self.progress.shape[1] - 1)
        return self.progress[np.arange(len(idx)), idx]

    def task_progress(self, step: int) -> float:
        """skill + composed progress at ``step``: a clock that runs 0..n_skills over the episode."""
        i = min(step, self.steps - 1)
        if i < 0:
            return 0.0
        p = self.step_progress[i]
        return float(self.skill[i] + (0.0 if np.isnan(p) else p))

    # ------------------------------------------------------------------ io
    def save(self, path: Path) -> Path:
        """Write to ``path`` (.npz), atomically: a temporary name, then a rename."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {k: getattr(self, k) for k in _ARRAYS}
        arrays.update({f"object.{n}": p for n, p in self.objects.items()})
        if self.particles is not None:
            arrays["particles"] = self.particles
        meta = dict(self.meta, trace_version=TRACE_VERSION, objects=list(self.objects))
        if self.scene_meshes:
            arrays.update(_pack_scene(self.scene_meshes, self.scene_poses, self.steps))
            meta["scene_bodies"] = list(self.scene_meshes)
        if self.camera is not None:  # JPEG per image: a tenth of the deflated pixels
            frames = self.camera_jpeg()
            arrays["camera_jpeg"] = np.frombuffer(b"".join(frames), dtype=np.uint8)
            arrays["camera_offsets"] = np.cumsum([0, *map(len, frames)]).astype(np.int64)
        with atomic_file(path) as tmp:
            np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **arrays)
        return path

    @classmethod
    def load(cls, path: Path) -> EpisodeTrace:
        """Read a trace written by :meth:`save`; an ``.rrd`` path reads its sidecar."""
        path = trace_path(path)
        with np.load(path, allow_pickle=False) as f:
            if "meta" not in f.files:
                raise ValueError(f"{path}: not a msgbench episode trace (no meta)")
            meta = json.loads(str(f["meta"]))
            if meta.get("trace_version") != TRACE_VERSION:
                raise ValueError(f"{path}: trace version {meta.get('trace_version')}, this msgbench reads "
                                 f"version {TRACE_VERSION}; record the episode again")
            objects = {n: f[f"object.{n}"] for n in meta["objects"]}
            particles = f["particles"] if "particles" in f.files else None
            meshes, poses = _unpack_scene(f, meta.get("scene_bodies") or [])
            camera = _decode_camera(f["camera_jpeg"], f["camera_offsets"]) if "camera_jpeg" in f.files else None
            return cls(meta=meta, objects=objects, particles=particles, scene_meshes=meshes, scene_poses=poses,
                       camera=camera, **{k: f[k] for k in _ARRAYS})

    def camera_jpeg(self) -> list[bytes]:
        """The camera images as JPEG files (quality ``CAMERA_JPEG_QUALITY``), encoded once."""
        if self.camera is None:
            return []
        if getattr(self, "_jpeg", None) is None or len(self._jpeg) != len(self.camera):
            self._jpeg = [_encode_jpeg(im) for im in self.camera]
        return self._jpeg

    # ------------------------------------------------------------ building
    @classmethod
    def from_episode(cls, episode, spec, *, stream_labels: Sequence[Sequence[str]] | None = None,
                     meta: Mapping[str, Any] | None = None) -> EpisodeTrace:
        """Gather an ``Episode`` (``msgbench.tasks.rollout``; batch row 0) into a trace.

        Args:
            episode: the episode; its ``objects`` and ``chunks`` are used when recorded
                (``RolloutConfig(record_objects=True, record_chunks=True)``).
            spec: its TaskSpec (skill names, default stream labels).
            stream_labels: per skill, a label per stream (source first). Default: the
                skill's frames when the call has as many streams, else ``stream<f>``.
            meta: extra JSON-serialisable keys (composer, weighting, cell, ...).
        """
        S, C = int(episode.steps), len(episode.calls)
        calls = np.asarray(episode.calls, dtype=np.int64)
        n_exec = np.diff(np.append(calls, S)).astype(np.int64)
        skill = _np(episode.skill).astype(np.int64).reshape(S)
        call_skill = np.array([skill[min(c, S - 1)] if S else 0 for c in calls], dtype=np.int64)
        diags = [_row0(d) for d in episode.diagnostics]
        T = _horizon(episode, diags)
        composed = np.full((C, T, 7), np.nan)
        composed_grip, progress = np.full((C, T), np.nan), np.full((C, T), np.nan)
        for c, chunk in enumerate(episode.chunks or []):
            composed[c], composed_grip[c] = _np(chunk.poses[0]), _np(chunk.gripper[0])
            progress[c] = _np(chunk.progress[0])
        n_frames = [len(s.stream_frames) for s in spec.skills]
        F_call = np.array([_n_streams(d, n_frames[k]) for d, k in zip(diags, call_skill)], dtype=np.int64)
        F = max(1, int(F_call.max(initial=1)))
        K = max((d.particles.shape[1] for d in diags if d is not None and d.particles is not None), default=0)
        weights, samples = np.full((C, F, 7), np.nan), np.full((C, F, T, 7), np.nan)
        particles = np.full((C, F, K, T, 7), np.nan) if K > 1 else None
        for c, d in enumerate(diags):
            f = F_call[c]
            if f == 0:
                continue
            if d is not None:
                samples[c, :f] = d.stream_samples
            else:  # a lone stream passed straight through: its sample is the chunk
                samples[c, 0] = composed[c]
            if np.isnan(composed[c]).all():  # no recorded chunk: the lead particle, or the lone stream
                lead = None if d is None else d.composed_particles
                composed[c] = lead[0] if lead is not None else (samples[c, 0] if f == 1 else np.nan)
            if d is not None and d.weights_chunk is not None:
                weights[c, :f] = d.weights_chunk[:, min(n_exec[c], T) - 1]
            elif d is not None and d.weights is not None:
                weights[c, :f] = d.weights
            elif f == 1:
                weights[c, 0] = 1.0
            if particles is not None and d is not None and d.particles is not None:
                particles[c, :f, : d.particles.shape[1]] = d.particles
        step_progress = np.full(S, np.nan)
        for c in range(C):
            n = min(int(n_exec[c]), T)
            step_progress[calls[c]: calls[c] + n] = progress[c, :n]
        info = {"task": spec.name, "seed": int(episode.seed), "success": bool(episode.success), "steps": S,
                "wall_time": float(episode.wall_time), "skill_timeouts": list(episode.skill_timeouts),
                "skills": [s.name for s in spec.skills],
                "streams": _labels(spec, stream_labels, F_call, call_skill)}
        info.update(meta or {})
        objects = {n: _np(p) for n, p in (episode.objects or {}).items()}
        meshes, poses = getattr(episode, "scene_meshes", None), getattr(episode, "scene_poses", None)
        if meshes:
            meshes = {n: {"vertices": np.asarray(m["vertices"], np.float32), "faces": np.asarray(m["faces"], np.int32),
                          "color": np.asarray(m["color"], np.float32)} for n, m in meshes.items()}
            poses = {n: _np(poses[n]).reshape(S + 1, 7) for n in meshes}
        else:
            meshes, poses = None, None
        frames = getattr(episode, "camera", None)
        camera = np.stack([np.asarray(im, dtype=np.uint8) for im in frames]) if frames else None
        if camera is not None and len(camera) != S + 1:
            raise ValueError(f"episode has {len(camera)} camera images for {S} steps (expected one after the "
                             "reset and one after every step)")
        return cls(meta=info, trajectory=_np(episode.trajectory), gripper=_np(episode.gripper).reshape(S),
                   skill=skill, step_progress=step_progress, objects=objects, calls=calls,
                   call_skill=call_skill, n_exec=n_exec, composed=composed, composed_gripper=composed_grip,
                   progress=progress, n_streams=F_call, weights=weights, stream_samples=samples,
                   particles=particles, scene_meshes=meshes, scene_poses=poses, camera=camera)


def _encode_jpeg(image: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(buf, format="JPEG", quality=CAMERA_JPEG_QUALITY)
    return buf.getvalue()


def _decode_camera(data: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    import io

    from PIL import Image

    raw = data.tobytes()
    return np.stack([np.asarray(Image.open(io.BytesIO(raw[a:b])).convert("RGB"))
                     for a, b in zip(offsets[:-1], offsets[1:])])


def _pack_scene(meshes: Mapping[str, Mapping[str, np.ndarray]], poses: Mapping[str, np.ndarray] | None,
                steps: int) -> dict[str, np.ndarray]:
    names = list(meshes)
    return {
        "scene_vertices": np.concatenate([np.asarray(meshes[n]["vertices"], np.float32) for n in names]),
        "scene_faces": np.concatenate([np.asarray(meshes[n]["faces"], np.int32) for n in names]),
        "scene_counts": np.array([[len(meshes[n]["vertices"]), len(meshes[n]["faces"])] for n in names], np.int64),
        "scene_colors": np.stack([np.asarray(meshes[n]["color"], np.float32) for n in names]),
        "scene_pose_array": np.stack([np.asarray(poses[n], np.float32) for n in names]) if poses
        else np.zeros((len(names), steps + 1, 7), np.float32),
    }


def _unpack_scene(f, names: Sequence[str]):
    if not names or "scene_vertices" not in f.files:
        return None, None
    vertices, faces, counts = f["scene_vertices"], f["scene_faces"], f["scene_counts"]
    colors, poses = f["scene_colors"], f["scene_pose_array"].astype(np.float64)
    v_end, f_end = np.cumsum(counts[:, 0]), np.cumsum(counts[:, 1])
    meshes, out_poses = {}, {}
    for i, name in enumerate(names):
        meshes[name] = {"vertices": vertices[v_end[i] - counts[i, 0]: v_end[i]],
                        "faces": faces[f_end[i] - counts[i, 1]: f_end[i]], "color": colors[i]}
        out_poses[name] = poses[i]
    return meshes, out_poses


def _row0(diag: Diagnostics | None) -> Diagnostics | None:
    """Batch row 0 of a call's diagnostics, its tensors as float64 numpy arrays."""
    return None if diag is None else dataclasses.replace(diag, **{k: _np(v[0]) for k, v in diag.tensors().items()})


def _horizon(episode, diags: list[Diagnostics | None]) -> int:
    if episode.chunks:
        return int(episode.chunks[0].poses.shape[1])
    for d in diags:
        if d is not None:
            return int(d.stream_samples.shape[1])
    return 1


def _n_streams(diag: Diagnostics | None, n_frames: int) -> int:
    if diag is not None:
        return int(diag.stream_samples.shape[0])
    return 1 if n_frames == 1 else 0  # MSGPolicy passes a lone stream through without diagnostics


def _labels(spec, given, F_call: np.ndarray, call_skill: np.ndarray) -> list[list[str]]:
    out = []
    for k, s in enumerate(spec.skills):
        if given is not None:
            out.append([str(x) for x in given[k]])
            continue
        seen = F_call[call_skill == k]
        f = int(seen.max()) if len(seen) else len(s.stream_frames)
        out.append(list(s.stream_frames) if f == len(s.stream_frames) else [f"stream{i}" for i in range(f)])
    return out


def read_meta(path: Path) -> dict[str, Any]:
    """Only the meta of a trace (task, seed, success, ...), without reading its arrays."""
    with np.load(trace_path(path), allow_pickle=False) as f:
        return json.loads(str(f["meta"]))


def trace_path(path: Path) -> Path:
    """The trace file of an episode: ``path`` itself, or the sidecar of an ``.rrd``."""
    path = Path(path)
    return path.with_suffix(TRACE_SUFFIX) if path.suffix == ".rrd" else path


def is_trace(path: Path) -> bool:
    """Whether ``path`` is an episode trace (an .npz holding msgbench's meta)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            return "meta" in f.files and "trajectory" in f.files
    except (OSError, ValueError):
        return False


def find_traces(path: Path) -> list[Path]:
    """Every episode trace at ``path``: one file (.npz, or an .rrd's sidecar), or a folder
    searched recursively (a cell, or a whole suite's results), in sorted order."""
    path = Path(path)
    if path.is_dir():
        return [p for p in sorted(path.rglob(f"*{TRACE_SUFFIX}")) if not p.name.startswith(".") and is_trace(p)]
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    p = trace_path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{path}: no episode trace (record_episode writes {p.name} next to it)")
    return [p]
