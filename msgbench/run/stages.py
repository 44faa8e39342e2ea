"""The stages a worker runs: record demos, train one stream, evaluate one cell.

Each takes plain data and artefact bytes and returns bytes and rows, so it runs the
same in a Ray worker on another machine as in this process. Nothing here knows Ray.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np
import torch

from msgbench.cache import content_key
from msgbench.checksum import read_folder
from msgbench.compose.policy import MSGPolicy
from msgbench.data.dataset import stream_samples
from msgbench.data.demos import load_demo_set
from msgbench.data.skills import skill_timeouts
from msgbench.perception.camera import CameraConfig
from msgbench.perception.metrics import frame_error
from msgbench.perception.source import KeypointFrameSource
from msgbench.policy.checkpoint import load_stream
from msgbench.policy.single import SingleStreamPolicy
from msgbench.policy.store import get_stream
from msgbench.run.artefacts import (
    Files,
    local_file,
    local_folder,
    node_cache,
)
from msgbench.suite.plan import Cell, DemoJob, StreamJob, task_spec
from msgbench.suite.schema import Method
from msgbench.tasks.batch import as_batch
from msgbench.tasks.env import make_envs
from msgbench.tasks.recording import get_demos
from msgbench.tasks.rollout import LoopTiming, run_episodes
from msgbench.tasks.scene_meshes import camera_env_kwargs
from msgbench.viz.record import record_episode

# Streams evaluate in float64. In float32 a network's output for one row changes by about
# 1e-7 with the number of rows beside it (oneDNN/MKL pick kernels by batch size), and
# contact physics grows that to centimetres within 30 steps: an episode's result would
# depend on its batch. In float64 batched and lone episodes agree bit for bit (tests/
# test_batched_eval.py). Float32 over fixed row blocks (policy.stream.EVAL_ROWS) is batch-
# invariant too, but on this CPU it is no faster at the policy level
# (benchmarks/eval_dtype.py), so float64 stays.
EVAL_DTYPE = torch.float64


def _threads(n: int) -> None:
    torch.set_num_threads(max(1, n))


def local_demos(job: DemoJob, files: Files):
    """The demo set, unpacked once per node under its content key (a copy that does not
    verify, or differs from the one sent, is replaced)."""
    return load_demo_set(local_folder(files, job.path(node_cache())))


def n_samples(job: StreamJob, demos) -> int:
    s = stream_samples(demos.demos, job.choice.skill, job.choice.frame, job.cfg.horizon, job.cfg.frame_rule,
                       job.choice.context)
    return int(s.obs.shape[0])


def run_demo_job(job: DemoJob, threads: int = 1) -> Files:
    """Record the demo set (ManiSkill physics) and return its folder's files."""
    _threads(threads)
    with tempfile.TemporaryDirectory(prefix="msgbench-demos-") as root:
        ds = get_demos(job.spec, job.n, job.seed, root=Path(root))
        return read_folder(ds.path)


def run_stream_job(job: StreamJob, demo_files: Files, threads: int = 1,
                   held_out_files: Files | None = None) -> tuple[bytes, dict[str, Any]]:
    """Train one stream; returns the checkpoint's bytes and what the record needs (the
    steps it ran: fewer than its budget where it stopped early)."""
    _threads(threads)
    demos = local_demos(job.demos, demo_files)
    held_out = None
    if job.held_out is not None:
        if held_out_files is None:
            raise ValueError(f"stream {job.choice.frame} (skill {job.choice.skill}) stops early but was given "
                             "no held-out demos")
        held_out = local_demos(job.held_out, held_out_files)
    m = n_samples(job, demos)
    train = job.train_config(m)
    t0, c0 = time.perf_counter(), time.process_time()
    with tempfile.TemporaryDirectory(prefix="msgbench-stream-") as root:
        # the training state goes to the node's cache, which outlives the job: a run cut
        # short (Ctrl-C, the machine's session ending) resumes the stream where it was
        model, _ = get_stream(demos, job.choice, job.cfg, train, root=Path(root), held_out=held_out,
                              resume_dir=node_cache() / "training")
        path = job.path(m, Path(root))
        blob = path.read_bytes()
    fit = model.fit_record
    info = dict(samples=m, steps=fit.steps, resumed_at=fit.resumed_at, budget=train.steps,
                seconds=time.perf_counter() - t0,
                cpu_seconds=time.process_time() - c0, threads=threads)
    if fit.best_step is not None:
        info.update(best_step=fit.best_step, held_out_error=fit.held_out_error)
    return blob, info


def build_policy(m: Method, streams, demos, *, seed: int, exec_horizon: int):
    """A method's policy over loaded streams (per skill, frame order); ``demos`` give the
    particles' start poses. Takes the method and options, not a cell, so benchmarks build
    the same policy as a run without a cell to fake."""
    if not m.is_msg:
        return SingleStreamPolicy([s[0] for s in streams], steps=m.resolved_steps, seed=seed)
    cfg = m.compose_config()
    starts = None
    if cfg.particles > 1:  # particles' virtual poses are drawn from the demos' EE start poses
        starts = torch.stack([torch.as_tensor(d.ee_pose[0]) for d in demos.demos])
    return MSGPolicy([list(s) for s in streams], cfg, exec_horizon=exec_horizon, seed=seed, start_poses=starts)


def _trace(episode, spec, cell: Cell, index: int) -> Files:
    """The episode's trace files (Rerun recording and its sidecar)."""
    labels = [[s.choice.frame for s in skill] for skill in cell.streams]
    name = f"episode_{index:03d}_seed{episode.seed}.rrd"
    with tempfile.TemporaryDirectory(prefix="msgbench-trace-") as root:
        record_episode(episode, spec, Path(root) / name, stream_labels=labels,
                       meta=dict(cell=cell.key, method=cell.method.label(), task=spec.name,
                                 train_seed=cell.seed, demos=cell.n_demos, variation=cell.variation))
        return read_folder(Path(root))


class EnvPool:
    """A worker's envs, kept across the cells it evaluates: a cell whose task, scene and
    batch size match a kept batch reuses it instead of making its envs again. Results do
    not depend on it: an env that has run an episode is rebuilt at its next reset
    (``tasks.batch.CpuEnvs.reset``), as between the batches of one cell. At most ``keep``
    batches are kept (a cell's traced batch with a render backend and its other batches)."""

    def __init__(self, keep: int = 2):
        self.keep = keep
        self.kept: dict[str, Any] = {}  # key -> envs, oldest first

    def get(self, spec, n: int, render: bool, variation: dict[str, Any] | None, kwargs: dict[str, Any]):
        key = content_key(dict(task=spec.name, env_id=spec.env_id, env_kwargs=dict(spec.env_kwargs), n=n,
                               render=render, task_variation=dict(spec.variation),  # a level's options
                               variation=variation or {}, kwargs=kwargs))
        envs = self.kept.pop(key, None)
        if envs is None:
            envs = make_envs(spec, n, render=render, variation=variation or None, **kwargs)
        self.kept[key] = envs  # now the newest
        while len(self.kept) > self.keep:
            self.kept.pop(next(iter(self.kept))).close()
        return envs

    def close(self) -> None:
        for envs in self.kept.values():
            envs.close()
        self.kept = {}


WORKER_ENVS = EnvPool()  # one per worker process (Ray keeps a worker's module state between its tasks)


def run_cell_job(cell: Cell, demo_files: Files, stream_blobs: list[list[bytes]],
                 threads: int = 1, pool: EnvPool = WORKER_ENVS) -> dict[str, Any]:
    """Run the cell's episodes in ManiSkill; returns per-episode rows and trace files.
    The envs come from ``pool`` and stay there for the worker's next cell."""
    _threads(threads)
    t0, c0 = time.perf_counter(), time.process_time()
    spec = task_spec(cell.task)
    demos = local_demos(cell.demos, demo_files)
    streams = []
    for skill_jobs, blobs in zip(cell.streams, stream_blobs):
        skill = []
        for job, blob in zip(skill_jobs, blobs):
            path = local_file(blob, job.path(n_samples(job, demos) if job.epochs else None, node_cache()))
            skill.append(load_stream(path).to(EVAL_DTYPE))
        streams.append(skill)
    policy = build_policy(cell.method, streams, demos, seed=cell.seed, exec_horizon=cell.eval.exec_horizon)
    source, env_kwargs, variation = None, {}, dict(cell.variation_options)
    if cell.method.frame_source != "sim":
        source, env_kwargs, variation = keypoint_source(cell, spec, demos)
    seeds = list(cell.eval_seeds)
    size = batch_size(cell.eval.batch, len(seeds), camera=source is not None)
    camera = bool(cell.trace_camera) and cell.trace_episodes > 0
    cfg = cell.eval.rollout_config(skill_timeouts([d.skill for d in demos.demos], spec.n_skills),
                                   record_objects=True, record_chunks=True, record_scene=True,
                                   record_camera=camera)  # for the traced episodes only (``record=``)
    rows, traces, timing = [], {}, LoopTiming()
    try:
        for start, stop, render in _batches(len(seeds), size, cell.trace_episodes if camera else 0):
            batch = seeds[start:stop]
            kwargs = dict(env_kwargs)
            if render:  # a render backend for the traced episodes' camera images
                kwargs.update(camera_env_kwargs())
            envs = pool.get(spec, len(batch), render, variation, kwargs)
            traced = [i for i in range(len(batch)) if start + i < cell.trace_episodes]
            episodes = run_episodes(spec, envs, policy, batch, cfg, frame_source=source, record=traced,
                                    timing=timing)
            for i, ep in enumerate(episodes):
                rows.append(dict(episode=start + i, seed=ep.seed, success=bool(ep.success),
                                 success_at_end=ep.success_at_end, success_step=ep.success_step, steps=int(ep.steps),
                                 wall_time=float(ep.wall_time), skill_timeouts=list(map(int, ep.skill_timeouts))))
                if source is not None:
                    rows[-1].update(source.episode_errors(i))
                if i in traced:
                    try:
                        out = _trace(ep, spec, cell, start + i)
                    except Exception:  # a trace must never cost the episode's result
                        rows[-1]["trace_error"] = traceback.format_exc(limit=3)
                        out = None
                    if out is not None:
                        traces.update(out)
    except BaseException:  # envs left mid-episode by an error are not kept
        pool.close()
        raise
    return dict(episodes=rows, traces=traces, seconds=time.perf_counter() - t0, batch=size,
                cpu_seconds=time.process_time() - c0, threads=threads, timing=dataclasses.asdict(timing))


# One worker's episodes in flight at once. Envs cost little memory (measured: a state-only
# CPU env adds about 1 MB, a camera env about 10 MB after a render; docs/design.md, DESIGN notes);
# the cap bounds a call's rows (B x K) and the diagnostics a batch holds until it ends.
MAX_BATCH = 64
MAX_BATCH_CAMERA = 16


def _batches(n: int, size: int, rendered: int) -> list[tuple[int, int, bool]]:
    """(start, stop, render) of each batch of n episodes: the first ``rendered`` (traced
    with camera images) in their own batch of render-capable envs, the rest ``size`` at a
    time. Results do not depend on the split."""
    rendered = min(rendered, n)
    out = [(0, rendered, True)] if rendered else []
    out += [(s, min(s + size, n), False) for s in range(rendered, n, size)]
    return out


def batch_size(asked: int | None, episodes: int, *, camera: bool = False) -> int:
    """The episodes run together: the suite's ``eval.batch``, else all the cell's episodes,
    capped (MAX_BATCH; MAX_BATCH_CAMERA with rendered cameras)."""
    cap = MAX_BATCH_CAMERA if camera else MAX_BATCH
    return max(1, min(episodes, asked if asked is not None else cap))


class MeasuredSource:
    """A keypoint frame source that also reads the simulator's ground truth at every read,
    for the frame-estimation error (cm, degrees up to the objects' symmetry) per episode
    (per batch row)."""

    def __init__(self, inner, symmetry: str):
        self.inner, self.symmetry = inner, symmetry
        self.errors: dict[int, list[tuple[float, float, bool]]] = {}

    def reset(self, env, spec) -> None:
        self.inner.reset(env, spec)
        self.spec, self.errors = spec, {}

    def read(self, env, names, rows=None):
        env = as_batch(env)
        out = self.inner.read(env, names, rows)
        record = self.inner.diagnostics[-1] if self.inner.diagnostics else {"frames": {}}
        rows = record.get("rows", [0])
        for name, poses in out.items():
            kinds = [r.get("source") for r in record["frames"].get(name, [])]
            for j, row in enumerate(rows):
                if j < len(kinds) and kinds[j] == "ground_truth":
                    continue
                scene, index = env.locate(row)
                gt = self.spec.frame_readers[name](scene).to(torch.float64)[index]
                pos, rot = frame_error(poses[j:j + 1].numpy(), gt[None].numpy(), self.symmetry)
                ok = j < len(kinds) and kinds[j] == "estimate"
                self.errors.setdefault(row, []).append((float(pos.mean()), float(rot.mean()), ok))
        return out

    def episode_errors(self, row: int = 0) -> dict[str, float]:
        """Mean errors of episode ``row`` over every read (what the policy got, fallbacks
        included) and over the accepted reads alone, and the share of reads accepted."""
        e = np.array(self.errors.get(row, []), dtype=float).reshape(-1, 3)
        ok = e[:, 2] > 0
        mean = lambda x: float(x.mean()) if len(x) else float("nan")  # noqa: E731
        return dict(frame_pos_cm=mean(e[:, 0]), frame_rot_deg=mean(e[:, 1]), frame_accepted=mean(e[:, 2]),
                    frame_pos_cm_accepted=mean(e[ok, 0]), frame_rot_deg_accepted=mean(e[ok, 1]))


def keypoint_source(cell: Cell, spec, demos):
    """The cell's keypoint frame source (references from the first demo, rendered in the
    suite's reference scene), the env kwargs of its camera, and the evaluation scene (the
    cell's variation, as the suite gives it: the same scene as the ground-truth methods)."""
    p = cell.perception
    camera = CameraConfig()
    kind = cell.method.frame_source
    backbone = {"weights": p["dino_weights"]} if kind == "dino" and p.get("dino_weights") else None
    inner = KeypointFrameSource.from_demo(spec, demos.demos[0], kind, camera=camera,
                                          variation=dict(p["reference"]), min_confidence=p["min_confidence"],
                                          backbone_options=backbone)
    return MeasuredSource(inner, p["symmetry"]), camera.env_kwargs(), dict(cell.variation_options)

