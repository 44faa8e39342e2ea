"""Demo sets: their storage format, content key and loading (recording them is the
simulator's: :mod:`msgbench.tasks.recording`).

A demo set is stored in ManiSkill's own trajectory format, as its ``RecordEpisode``
wrapper writes it (``trajectories.h5`` + ``trajectories.json``), so ManiSkill's tools
read our files. Each ``traj_i`` group also holds a ``msgbench`` group with the per-step
quantities MSG trains on. A ``manifest.json`` with file hashes is written last, then a
``SHA256SUMS`` of every file (manifest included, see :mod:`msgbench.checksum`); a set
without them, or whose hashes differ, is corrupt and is never reused.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from msgbench import versions
from msgbench.cache import cache_root, content_key
from msgbench.checksum import SUMS_NAME, ChecksumError, read_folder, sha256_file, sums_text, verify_folder
from msgbench.data.skills import segment_by_gripper

FORMAT_VERSION = 2  # 2: SHA256SUMS beside the manifest
H5_NAME = "trajectories.h5"
JSON_NAME = "trajectories.json"
MANIFEST_NAME = "manifest.json"
# demos no stream trains on, for early stopping and the chunk error: reset seeds inside the
# validation range, past its episodes (val seeds from 5000, test seeds from 10000)
HELD_OUT_SEED = 7_000
HELD_OUT_DEMOS = 5  # per task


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


def demo_key(task: str, env_id: str, expert_version: int, seed: int, n: int,
             env_kwargs: dict, variation: dict, style: str = "planner") -> str:
    """Content key of a demo set: exactly the options that change it (the demo style only
    when it is not the planner's, so the keys of before demo styles existed hold)."""
    payload = dict(format=FORMAT_VERSION, code=versions.DEMO_VERSION, task=task, env_id=env_id,
                   expert_version=expert_version, seed=seed, n=n, env_kwargs=env_kwargs, variation=variation)
    if style != "planner":
        payload["style"] = style
    return content_key(payload)


def demo_set_dir(task: str, key: str, root: Path | None = None) -> Path:
    """The folder of the demo set ``key`` of ``task`` in the cache at ``root``."""
    return (root or cache_root()) / "demos" / task / key


def write_msgbench_groups(h5_path: Path, episodes: list[dict[str, Any]]) -> None:
    """Add each kept episode's per-step quantities (ee_pose, target_pose, gripper, skill,
    root_pose, objects, frames; as :class:`Demo` names them) and its seed to the ``msgbench``
    group of its ``traj_i``, in the h5 file RecordEpisode wrote."""
    import h5py

    with h5py.File(h5_path, "a") as f:
        for i, d in enumerate(episodes):
            grp = f[f"traj_{i}"].create_group("msgbench")
            for name in ("ee_pose", "target_pose", "gripper", "skill", "root_pose"):
                grp.create_dataset(name, data=d[name])
            for kind in ("objects", "frames"):
                sub = grp.create_group(kind)
                for name, arr in d[kind].items():
                    sub.create_dataset(name, data=arr)
            grp.attrs["seed"] = d["seed"]


def write_manifest(folder: Path, meta: dict[str, Any]) -> dict[str, Any]:
    """Finish a recorded folder: the manifest (``meta`` with the file hashes, the format and
    the code version), then its SHA256SUMS. Returns the manifest."""
    folder = Path(folder)
    meta = dict(meta, files={name: sha256_file(folder / name) for name in (H5_NAME, JSON_NAME)},
                format=FORMAT_VERSION, code_version=versions.DEMO_VERSION)
    (folder / MANIFEST_NAME).write_text(json.dumps(meta, indent=2))
    seal_folder(folder)
    return meta


def seal_folder(path: Path) -> None:
    """Write the folder's ``SHA256SUMS`` (of every other file in it)."""
    (Path(path) / SUMS_NAME).write_bytes(sums_text(read_folder(path)))


SKILL_SOURCES = ("expert", "gripper")


def relabel_skills(ds: DemoSet, source: str, n_skills: int | None = None) -> DemoSet:
    """Skill labels from the expert (as stored) or, for demos from elsewhere, from gripper events."""
    if source not in SKILL_SOURCES:
        raise ValueError(f"unknown skill source {source!r}; allowed: {', '.join(SKILL_SOURCES)}")
    if source == "gripper":
        for d in ds.demos:
            d.skill = segment_by_gripper(d.gripper, n_skills)
    return ds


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
