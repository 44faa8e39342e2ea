"""Recording demo sets: the scripted expert run in ManiSkill, stored in the format of
:mod:`msgbench.data.demos` (ManiSkill's own trajectory files, our per-step keys, a
manifest and SHA256SUMS), cached under the demo set's content key.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from msgbench.atomic import atomic_folder
from msgbench.data.demos import (
    H5_NAME,
    DemoSet,
    demo_set_dir,
    load_demo_set,
    relabel_skills,
    write_manifest,
    write_msgbench_groups,
)
from msgbench.tasks.env import make_env, read_frames, read_objects, root_pose, tcp_pose
from msgbench.tasks.motion import ExpertBudgetExceeded, Motion
from msgbench.tasks.spec import TaskSpec


class _StepLog:
    """Per-step quantities that RecordEpisode does not store, read after each step."""

    def __init__(self, spec: TaskSpec, env):
        self._read = lambda: (tcp_pose(env), read_objects(spec, env), read_frames(spec, env))
        self.ee, self.objects, self.frames = [], {n: [] for n in spec.objects}, {n: [] for n in spec.frame_readers}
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


def record_demos(spec: TaskSpec, n: int, seed: int, out_dir: Path, *, max_tries: int | None = None,
                 progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Run the expert from seeds ``seed, seed+1, ...`` until ``n`` successes; write them.

    Only successful episodes are kept. Returns the metadata written to the manifest.

    Raises:
        RuntimeError: fewer than ``n`` successes within ``max_tries`` seeds (default 3n).
    """
    from mani_skill.utils.wrappers.record import RecordEpisode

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
            m = Motion(env, on_step=log.on_step, max_steps=spec.max_episode_steps, style=spec.demo_style)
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

    write_msgbench_groups(out_dir / H5_NAME, kept)
    return dict(task=spec.name, env_id=spec.env_id, expert_version=spec.expert_version, demo_style=spec.demo_style,
                seeds=[d["seed"] for d in kept], tried=tried, n=n,
                success_rate=len(kept) / len(tried), skills=[s.name for s in spec.skills])


def write_demo_set(spec: TaskSpec, n: int, seed: int, dest: Path, **kwargs) -> dict[str, Any]:
    """Record into a temporary folder beside ``dest``, add the manifest, then rename."""
    with atomic_folder(dest) as tmp:
        return write_manifest(tmp, record_demos(spec, n, seed, tmp, **kwargs))


def demo_dir(spec: TaskSpec, n: int, seed: int = 0, root: Path | None = None) -> Path:
    """Where the demo set of (task, expert version, seeds, env kwargs) is cached."""
    return demo_set_dir(spec.name, spec.demo_key(n, seed), root)


def get_demos(spec: TaskSpec, n: int, seed: int = 0, *, root: Path | None = None, skills: str = "expert",
              progress: Callable[[int, int], None] | None = None) -> DemoSet:
    """The cached demo set for (task, expert version, seeds, env kwargs), recorded if absent.

    ``skills`` picks the skill labels: the expert's own, or gripper-event splitting.
    A corrupt entry raises DemoFileError rather than being reused or silently replaced.
    """
    dest = demo_dir(spec, n, seed, root)
    if not dest.exists():
        write_demo_set(spec, n, seed, dest, progress=progress)
    return relabel_skills(load_demo_set(dest), skills, spec.n_skills)
