"""Rerun recordings of episodes, written post hoc from an ``Episode``: one ``.rrd`` per
episode plus its trace (``.npz``, see :mod:`msgbench.viz.trace`) beside it.

    record_episode(episode, spec, path, *, stream_labels=None, meta=None) -> Path

Each call makes its own ``rr.RecordingStream`` (never the global one), so it is safe in a
Ray worker. Open the file with ``rerun episode.rrd``; its default blueprint shows the 3D
scene beside time series of the weights, the progress, the skill and success.

Timelines: ``step`` (sim step), ``chunk`` (policy call), ``progress`` (skill index plus
the composed progress, in thousandths: 0..1000 * n_skills over an episode).

Entities (``<skill>/<label>`` names a stream, e.g. ``grasp/EE``):

- ``world/ee``, ``world/objects/<name>``: Transform3D + axes at every step.
- ``world/trajectory``: the executed TCP path so far (line strip), at every step.
- ``world/chunk/composed``: each call's composed chunk (line strip).
- ``world/chunk/streams/<skill>/<label>``: each stream's own world sample (line strip).
- ``world/chunk/particles/<skill>/<label>``: its particles (points), when K > 1.
- ``weights/<group>/<skill>/<label>``: Scalars per call, group in position, rotation,
  gripper (the mean weight of the group's dimensions; the streams of a call sum to 1).
- ``progress/predicted``, ``skill``, ``gripper``: Scalars per step; ``success``: Scalars
  at the last step; ``summary``: a static text document.
- ``world/scene/<body>`` (when the episode recorded its scene): a static Mesh3D in the
  body's frame (``world/scene/panda/panda_link3``, ``world/scene/cube``,
  ``world/scene/table-workspace``, ...) and its Transform3D at every step (static for
  a body that never moves). The viewer's scene nodes have the same names.
- ``camera`` (with camera images): an EncodedImage (JPEG) at every step.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from msgbench.atomic import atomic_file
from msgbench.viz.style import COMPOSED_COLOR, TRAJECTORY_COLOR, stream_color
from msgbench.viz.trace import GROUPS, EpisodeTrace, trace_path

APP_ID = "msgbench"


def record_episode(episode, spec, path: Path, *, stream_labels: Sequence[Sequence[str]] | None = None,
                   meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``path`` (.rrd) and its trace ``path.with_suffix(".npz")`` for one episode.

    Args:
        episode: a ``msgbench.tasks.rollout.Episode``; run it with
            ``RolloutConfig(record_objects=True, record_chunks=True)`` for object frames,
            composed chunks and progress (without them those entities are left out).
        spec: the episode's TaskSpec.
        path: the .rrd file to write.
        stream_labels: per skill, one label per stream, source first (default: the
            skill's frames).
        meta: extra JSON-serialisable keys stored in the trace and the summary.

    Returns:
        ``path``.
    """
    path = Path(path)
    if path.suffix != ".rrd":
        raise ValueError(f"record_episode writes an .rrd file, got {path}")
    trace = EpisodeTrace.from_episode(episode, spec, stream_labels=stream_labels, meta=meta)
    trace.save(trace_path(path))
    return write_rrd(trace, path)


def write_rrd(trace: EpisodeTrace, path: Path) -> Path:
    """Write one trace as a Rerun recording at ``path`` (temporary name, then rename)."""
    import rerun as rr

    path = Path(path)
    with atomic_file(path) as tmp:
        rec = rr.RecordingStream(APP_ID, recording_id=f"{trace.meta['task']}-{trace.meta['seed']}-{path.stem}")
        rec.set_log_time_enabled(False)  # byte-stable files: no wall-clock timeline
        rec.save(tmp, default_blueprint=blueprint(camera=trace.camera is not None))
        try:
            _log_static(rec, trace)
            _log_scene(rec, trace)
            _log_steps(rec, trace)
            _log_calls(rec, trace)
            rec.flush()
        finally:
            rec.disconnect()
    return path


def blueprint(camera: bool = False):
    """The default layout: the 3D scene (above the camera image, if any) beside weight,
    progress and skill time series."""
    import rerun.blueprint as rrb

    series = [rrb.TimeSeriesView(origin=f"weights/{g}", name=f"{g} weights") for g in GROUPS]
    series.append(rrb.TimeSeriesView(origin="/", contents=["progress/**", "skill", "success"],
                                     name="progress, skill, success"))
    scene = rrb.Spatial3DView(origin="world", name="scene")
    if camera:
        scene = rrb.Vertical(scene, rrb.Spatial2DView(origin="camera", name="camera"), row_shares=[2, 1])
    return rrb.Blueprint(
        rrb.Horizontal(scene, rrb.Vertical(*series), column_shares=[3, 2]),
        rrb.TimePanel(timeline="step"),
    )


def _rgba8(color) -> list[int]:
    return [int(round(255 * float(c))) for c in np.clip(color, 0.0, 1.0)]


def _log_scene(rec, trace: EpisodeTrace) -> None:
    """Each body's mesh once (static) and, for a body that never moves, its pose (static)."""
    import rerun as rr

    for name, mesh in (trace.scene_meshes or {}).items():
        entity = ["world", "scene", *name.split("/")]
        rec.log(entity, rr.Mesh3D(vertex_positions=mesh["vertices"], triangle_indices=mesh["faces"],
                                  albedo_factor=_rgba8(mesh["color"])), static=True)
        poses = trace.scene_poses[name]
        if np.ptp(poses, axis=0).max() < 1e-7:
            rec.log(entity, _transform(rr, poses[0]), static=True)


def _set_time(rec, step: int, chunk: int, progress: float) -> None:
    rec.set_time("step", sequence=int(step))
    rec.set_time("chunk", sequence=int(chunk))
    rec.set_time("progress", sequence=round(1000 * progress))


def _transform(rr, pose: np.ndarray):
    """A Transform3D from a wxyz pose (Rerun takes xyzw)."""
    w, x, y, z = pose[3:7]
    return rr.Transform3D(translation=pose[:3], quaternion=rr.Quaternion(xyzw=[x, y, z, w]))


def _log_static(rec, trace: EpisodeTrace) -> None:
    import rerun as rr

    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for k, skill in enumerate(trace.skill_names):
        for f, label in enumerate(trace.labels(k)):
            for g in GROUPS:
                series = rr.SeriesLines(colors=[stream_color(f)], names=f"{skill}/{label}")
                rec.log(["weights", g, skill, label], series, static=True)
    rec.log("progress/predicted", rr.SeriesLines(names="composed progress"), static=True)
    m = trace.meta
    text = "\n".join([f"# {m['task']} seed {m['seed']}: {'success' if m['success'] else 'failure'}",
                      f"steps {m['steps']}, wall time {m['wall_time']:.1f} s, skill timeouts {m['skill_timeouts']}",
                      "", "```json", json.dumps(m, indent=1, default=str), "```"])
    rec.log("summary", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)


def _log_steps(rec, trace: EpisodeTrace) -> None:
    import rerun as rr

    S = trace.steps
    moving = [(["world", "scene", *n.split("/")], p) for n, p in (trace.scene_poses or {}).items()
              if np.ptp(p, axis=0).max() >= 1e-7]
    jpegs = trace.camera_jpeg()  # the same files as in the trace
    for i in range(S + 1):
        _set_time(rec, i, trace.call_at(i), trace.task_progress(i))
        rec.log("world/ee", _transform(rr, trace.trajectory[i]), rr.TransformAxes3D(0.05))
        for entity, poses in moving:
            rec.log(entity, _transform(rr, poses[i]))
        if trace.camera is not None:
            rec.log("camera", rr.EncodedImage(contents=jpegs[i], media_type="image/jpeg"))
        for name, poses in trace.objects.items():
            rec.log(["world", "objects", name], _transform(rr, poses[i]), rr.TransformAxes3D(0.04))
        rec.log("world/trajectory", rr.LineStrips3D([trace.trajectory[: i + 1, :3]], colors=[TRAJECTORY_COLOR],
                                                    radii=0.002))
        if i < S:
            rec.log("skill", rr.Scalars(float(trace.skill[i])))
            rec.log("gripper", rr.Scalars(float(trace.gripper[i])))
            if np.isfinite(trace.step_progress[i]):
                rec.log("progress/predicted", rr.Scalars(float(trace.step_progress[i])))
    rec.log("success", rr.Scalars(float(trace.meta["success"])))


def _log_calls(rec, trace: EpisodeTrace) -> None:
    import rerun as rr

    weights, wprog = trace.group_weights(), trace.weight_progress()
    previous = None
    for c, step in enumerate(trace.calls):
        k = int(trace.call_skill[c])
        skill = trace.skill_names[k]
        p = wprog[c] if np.isfinite(wprog[c]) else 0.0
        _set_time(rec, step, c, k + p)
        if previous is not None and previous != skill:  # the old skill's streams leave the scene
            for part in ("streams", "particles"):
                rec.log(["world", "chunk", part, previous], rr.Clear(recursive=True))
        previous = skill
        if np.isfinite(trace.composed[c]).all():
            rec.log("world/chunk/composed", rr.LineStrips3D([trace.composed[c, :, :3]], colors=[COMPOSED_COLOR],
                                                            radii=0.003))
        labels = trace.labels(k)
        for f in range(int(trace.n_streams[c])):
            label, color = labels[f] if f < len(labels) else f"stream{f}", stream_color(f)
            if np.isfinite(trace.stream_samples[c, f]).all():
                rec.log(["world", "chunk", "streams", skill, label],
                        rr.LineStrips3D([trace.stream_samples[c, f, :, :3]], colors=[color], radii=0.002))
            if trace.particles is not None and np.isfinite(trace.particles[c, f]).all():
                pts = trace.particles[c, f, ..., :3].reshape(-1, 3)
                rec.log(["world", "chunk", "particles", skill, label], rr.Points3D(pts, colors=[color], radii=0.002))
            for g, group in enumerate(GROUPS):
                if np.isfinite(weights[c, f, g]):
                    rec.log(["weights", group, skill, label], rr.Scalars(float(weights[c, f, g])))
