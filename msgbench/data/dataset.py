"""Local-frame views of demos: one stream's training samples in its own frame.

The frame pose of each sample is read the way the rollout reads it (DESIGN.md):
``skill_start`` holds every frame at its pose at the skill's first step (the EE
frame is the EE pose there); ``every_chunk`` re-reads object frames at the sample's
own step, as the rollout does at every chunk.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

import msgbench.geometry as g
from msgbench.data.demos import Demo
from msgbench.data.skills import progress, spans
from msgbench.tasks.spec import EE_FRAME

FRAME_RULES = ("skill_start", "every_chunk")


@dataclasses.dataclass
class StreamSamples:
    """M samples of one stream (skill, frame). Poses wxyz, metres, float64.

    Attributes:
        obs: (M, 7) current EE pose in the frame (the condition).
        chunk: (M, T_p, 7) commanded EE poses of the next T_p actions, in the frame.
        gripper: (M, T_p) commanded gripper of those actions.
        progress: (M, T_p) skill progress of those actions.
        gripper_now: (M,) the last commanded gripper before the sample (1 at an episode's start).
        frame: (M, 7) world pose of the frame used for the sample.
        demo: (M,) demo index; step: (M,) action index within the demo.
    """

    obs: torch.Tensor
    chunk: torch.Tensor
    gripper: torch.Tensor
    progress: torch.Tensor
    gripper_now: torch.Tensor
    frame: torch.Tensor
    demo: torch.Tensor
    step: torch.Tensor

    def __len__(self) -> int:
        return len(self.obs)


def frame_pose_at(demo: Demo, frame: str, step: int, skill_start: int, rule: str) -> np.ndarray:
    """(7,) world pose of ``frame`` as the rollout reads it for a chunk starting at ``step``."""
    if rule not in FRAME_RULES:
        raise ValueError(f"unknown frame rule {rule!r}; allowed: {', '.join(FRAME_RULES)}")
    if frame == EE_FRAME:
        return demo.ee_pose[skill_start]
    if frame not in demo.frames:
        raise KeyError(f"frame {frame!r} not in the demo; it has {sorted(demo.frames)}")
    return demo.frames[frame][skill_start if rule == "skill_start" else step]


def stream_samples(demos: list[Demo], skill: int, frame: str, horizon: int = 16,
                   rule: str = "skill_start") -> StreamSamples:
    """Every action of skill ``skill`` in every demo, as a sample in ``frame``.

    Chunks that run past the skill's end are padded with its last action (progress 1).
    """
    rows: dict[str, list] = {k: [] for k in ("obs", "chunk", "grip", "prog", "now", "frame", "demo", "step")}
    for d_idx, demo in enumerate(demos):
        prog = progress(demo.skill)
        for start, end in spans(demo.skill):
            if int(demo.skill[start]) != skill:
                continue
            for t in range(start, end):
                idx = np.minimum(np.arange(t, t + horizon), end - 1)
                rows["obs"].append(demo.ee_pose[t])
                rows["chunk"].append(demo.target_pose[idx])
                rows["grip"].append(demo.gripper[idx])
                rows["prog"].append(prog[idx])
                rows["now"].append(demo.gripper[t - 1] if t > 0 else 1.0)
                rows["frame"].append(frame_pose_at(demo, frame, t, start, rule))
                rows["demo"].append(d_idx)
                rows["step"].append(t)
    if not rows["obs"]:
        raise ValueError(f"no demo has skill {skill}")
    as_t = lambda k, dt=torch.float64: torch.as_tensor(np.asarray(rows[k]), dtype=dt)  # noqa: E731
    frame_pose = as_t("frame")
    return StreamSamples(
        obs=g.to_local(as_t("obs"), frame_pose),
        chunk=g.to_local(as_t("chunk"), frame_pose.unsqueeze(1)),
        gripper=as_t("grip"), progress=as_t("prog"), gripper_now=as_t("now"),
        frame=frame_pose, demo=as_t("demo", torch.int64), step=as_t("step", torch.int64),
    )
