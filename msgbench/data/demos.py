"""Scripted demonstrations: record, store, cache and load.

A demo set is stored in ManiSkill's own trajectory format, as its ``RecordEpisode``
wrapper writes it (``trajectories.h5`` + ``trajectories.json``), so ManiSkill's tools
read our files. Each ``traj_i`` group also holds a ``msgbench`` group with the per-step
quantities MSG trains on. A ``manifest.json`` with file hashes is written last, then a
``SHA256SUMS`` of every file (manifest included, see :mod:`msgbench.checksum`); a set
without them, or whose hashes differ, is corrupt and is never reused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from msgbench import versions
from msgbench.atomic import atomic_folder
from msgbench.checksum import SUMS_NAME, ChecksumError, sha256_file, verify_folder

FORMAT_VERSION = 2  # 2: SHA256SUMS beside the manifest
H5_NAME = "trajectories.h5"
JSON_NAME = "trajectories.json"
MANIFEST_NAME = "manifest.json"


class DemoFileError(RuntimeError):
    """A demo file is missing, truncated or corrupt."""


@dataclasses.dataclass
class Demo:
    """One successful expert episode of N steps. Poses are world, wxyz, metres.

    Attributes:
        seed: the env reset seed.
        actions: (N, 7) ``pd_ee_pose`` actions, as executed.
        ee_pose: (N + 1, 7) TCP pose before each step and after the last.
        target_pose: (N, 7) commanded TCP pose of each action.
        gripper: (N,) commanded gripper of each action, 1 open, -1 closed.
        skill: (N,) skill id of each action, as the expert labelled it.
        objects: name -> (N + 1, 7) object poses.
        frames: name -> (N + 1, 7) frame poses (EE excluded: it is ``ee_pose``).
        root_pose: (7,) robot root pose.
    """

    seed: int
    actions: np.ndarray
    ee_pose: np.ndarray
    target_pose: np.ndarray
    gripper: np.ndarray
    skill: np.ndarray
    objects: dict[str, np.ndarray]
    frames: dict[str, np.ndarray]
    root_pose: np.ndarray

    @property
    def n_steps(self) -> int:
        return len(self.actions)


@dataclasses.dataclass
class DemoSet:
    """Demos of one task, loaded from a validated cache entry."""

    task: str
    key: str
    path: Path
    demos: list[Demo]
    meta: dict[str, Any]

    def __len__(self) -> int:
        return len(self.demos)


def cache_root() -> Path:
    """Where content-keyed artefacts live: ``$MSGBENCH_CACHE`` or ``~/.cache/msgbench``."""
    return Path(os.environ.get("MSGBENCH_CACHE", Path.home() / ".cache" / "msgbench"))


def demo_key(task: str, env_id: str, expert_version: int, seed: int, n: int,
             env_kwargs: dict, variation: dict) -> str:
    """Content key of a demo set: exactly the options that change it."""
    payload = dict(format=FORMAT_VERSION, code=versions.DEMO_VERSION, task=task, env_id=env_id,
                   expert_version=expert_version, seed=seed, n=n, env_kwargs=env_kwargs, variation=variation)
    blob = json.dumps(payload, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


# ---------------------------------------------------------------------- recording
class _StepLog:
    """Per-step quantities that RecordEpisode does not store, read after each step."""

    def __init__(self, spec, env):
        from msgbench.tasks.env import read_frames, read_objects, tcp_pose

        self._read = lambda: (tcp_pose(env), read_objects(spec, env), read_frames(spec, env))
        self.ee, self.objects, self.frames = [], {n: [] for n in spec.objects}, {n: [] for n in spec.frames}
        self.targets: list[np.ndarray] = []
        self.record()

    def record(self) -> None:
        ee, objects, frames = self._read()
        self.ee.append(ee[0].numpy())
        for name, pose in objects.items():
            self.objects[name].append(pose[0].numpy())
        for name, pose in frames.items():
            if name in self.frames:
                self.frames[name].append(pose[0].numpy())

    def on_step(self, motion) -> None:
        self.targets.append(motion.target[0].numpy().copy())
        self.record()


def record_demos(spec, n: int, seed: int, out_dir: Path, *, max_tries: int | None = None,
                 progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Run the expert from seeds ``seed, seed+1, ...`` until ``n`` successes; write them.

    Only successful episodes are kept. Returns the metadata written to the manifest.

    Raises:
        RuntimeError: fewer than ``n`` successes within ``max_tries`` seeds (default 3n).
    """
    import h5py
    from mani_skill.utils.wrappers.record import RecordEpisode

    from msgbench.tasks.env import make_env, root_pose
    from msgbench.tasks.motion import ExpertBudgetExceeded, Motion

    max_tries = max_tries or 3 * n
    out_dir.mkdir(parents=True, exist_ok=True)
    env = RecordEpisode(
        make_env(spec), output_dir=str(out_dir), trajectory_name=H5_NAME[:-3], save_video=False,
        save_on_reset=False, record_reward=False, source_type="scripted",
        source_desc=f"msgbench scripted expert for {spec.name}, version {spec.expert_version}",
    )
    kept: list[dict[str, Any]] = []
    tried = []
    try:
        s = seed
        while len(kept) < n:
            if len(tried) >= max_tries:
                raise RuntimeError(
                    f"{spec.name}: only {len(kept)} of {n} demos succeeded in {max_tries} seeds "
                    f"from {seed}; failed seeds {[t for t in tried if t not in {k['seed'] for k in kept}]}"
                )
            env.reset(seed=s)
            log = _StepLog(spec, env)
            m = Motion(env, on_step=log.on_step, max_steps=spec.max_episode_steps)
            try:
                spec.expert(m)
            except ExpertBudgetExceeded:
                pass
            tried.append(s)
            if m.success:
                env.flush_trajectory(save=True)
                kept.append(dict(
                    seed=s, actions=np.stack(m.actions), skill=np.asarray(m.skill_ids, np.int64),
                    ee_pose=np.stack(log.ee), target_pose=np.stack(log.targets),
                    gripper=np.stack(m.actions)[:, 6],
                    objects={k: np.stack(v) for k, v in log.objects.items()},
                    frames={k: np.stack(v) for k, v in log.frames.items()},
                    root_pose=root_pose(env)[0].numpy(),
                ))
                if progress:
                    progress(len(kept), n)
            else:
                env.flush_trajectory(save=False)
            s += 1
    finally:
        env.close()

    with h5py.File(out_dir / H5_NAME, "a") as f:
        for i, d in enumerate(kept):
            grp = f[f"traj_{i}"].create_group("msgbench")
            for name in ("ee_pose", "target_pose", "gripper", "skill", "root_pose"):
                grp.create_dataset(name, data=d[name])
            for kind in ("objects", "frames"):
                sub = grp.create_group(kind)
                for name, arr in d[kind].items():
                    sub.create_dataset(name, data=arr)
            grp.attrs["seed"] = d["seed"]
    return dict(task=spec.name, env_id=spec.env_id, expert_version=spec.expert_version,
                seeds=[d["seed"] for d in kept], tried=tried, n=n,
                success_rate=len(kept) / len(tried), skills=[s.name for s in spec.skills])


def write_demo_set(spec, n: int, seed: int, dest: Path, **kwargs) -> dict[str, Any]:
    """Record into a temporary folder beside ``dest``, add the manifest, then rename."""
    with atomic_folder(dest) as tmp:
        meta = record_demos(spec, n, seed, tmp, **kwargs)
        meta["files"] = {name: sha256_file(tmp / name) for name in (H5_NAME, JSON_NAME)}
        meta["format"] = FORMAT_VERSION
        meta["code_version"] = versions.DEMO_VERSION
        (tmp / MANIFEST_NAME).write_text(json.dumps(meta, indent=2))
        seal_folder(tmp)
    return meta


def seal_folder(path: Path) -> None:
    """Write the folder's ``SHA256SUMS`` (of every other file in it)."""
    from msgbench.checksum import sums_text

    files = {str(f.relative_to(path)): f.read_bytes() for f in sorted(Path(path).rglob("*")) if f.is_file()}
    (Path(path) / SUMS_NAME).write_bytes(sums_text(files))


SKILL_SOURCES = ("expert", "gripper")


def relabel_skills(ds: DemoSet, source: str, n_skills: int | None = None) -> DemoSet:
    """Skill labels from the expert (as stored) or, for demos from elsewhere, from gripper events."""
    if source not in SKILL_SOURCES:
        raise ValueError(f"unknown skill source {source!r}; allowed: {', '.join(SKILL_SOURCES)}")
    if source == "gripper":
        from msgbench.data.skills import segment_by_gripper

        for d in ds.demos:
            d.skill = segment_by_gripper(d.gripper, n_skills)
    return ds


def get_demos(spec, n: int, seed: int = 0, *, root: Path | None = None, skills: str = "expert",
              progress: Callable[[int, int], None] | None = None) -> DemoSet:
    """The cached demo set for (task, expert version, seeds, env kwargs), recorded if absent.

    ``skills`` picks the skill labels: the expert's own, or gripper-event splitting.
    A corrupt entry raises DemoFileError rather than being reused or silently replaced.
    """
    key = demo_key(spec.name, spec.env_id, spec.expert_version, seed, n,
                   dict(spec.env_kwargs), dict(spec.variation))
    dest = (root or cache_root()) / "demos" / spec.name / key
    if not dest.exists():
        write_demo_set(spec, n, seed, dest, progress=progress)
    return relabel_skills(load_demo_set(dest), skills, spec.n_skills)


def load_demo_set(path: Path) -> DemoSet:
    """Load and validate a demo set folder.

    Raises:
        DemoFileError: a file is missing, its hash does not match the manifest, or
            the h5 file cannot be read; the message names the file.
    """
    import h5py

    path = Path(path)
    manifest = path / MANIFEST_NAME
    if not manifest.is_file():
        raise DemoFileError(f"{manifest}: missing; the demo set was not finished. Delete {path} and rerun")
    try:
        verify_folder(path, f"delete {path} and rerun (msgbench run re-records it by itself)")
    except ChecksumError as e:
        raise DemoFileError(str(e)) from None
    try:
        meta = json.loads(manifest.read_text())
    except json.JSONDecodeError as e:
        raise DemoFileError(f"{manifest}: not valid JSON ({e}); delete {path} and rerun") from e
    for name, digest in meta.get("files", {}).items():
        f = path / name
        if not f.is_file():
            raise DemoFileError(f"{f}: missing; delete {path} and rerun")
        if sha256_file(f) != digest:
            raise DemoFileError(f"{f}: truncated or corrupt (hash differs from {manifest}); "
                                f"delete {path} and rerun")
    demos = []
    h5_path = path / H5_NAME
    try:
        with h5py.File(h5_path, "r") as f:
            for i in range(len(meta["seeds"])):
                g = f[f"traj_{i}"]
                m = g["msgbench"]
                demos.append(Demo(
                    seed=int(m.attrs["seed"]), actions=g["actions"][()],
                    ee_pose=m["ee_pose"][()], target_pose=m["target_pose"][()],
                    gripper=m["gripper"][()], skill=m["skill"][()],
                    objects={k: v[()] for k, v in m["objects"].items()},
                    frames={k: v[()] for k, v in m["frames"].items()},
                    root_pose=m["root_pose"][()],
                ))
    except (OSError, KeyError) as e:
        raise DemoFileError(f"{h5_path}: cannot be read ({e}); delete {path} and rerun") from e
    return DemoSet(task=meta["task"], key=path.name, path=path, demos=demos, meta=meta)
