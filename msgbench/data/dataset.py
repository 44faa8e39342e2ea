"""Local-frame views of demos: one stream's training samples in its own frame.

The frame pose of each sample is read the way the rollout reads it (docs/design.md):
``skill_start`` holds every frame at its pose at the skill's first step (the EE
frame is the EE pose there); ``every_chunk`` re-reads object frames at the sample's
own step, as the rollout does at every chunk. Frame names and their resolution:
:mod:`msgbench.frames`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

import msgbench.geometry as g
from msgbench.data.demos import Demo
from msgbench.data.skills import progress, spans
from msgbench.frames import EE_FRAME, FRAME_RULES, base_frames, resolve_frame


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
        context: (M, C, 7) poses of the context frames, in the frame (C may be 0).
        demo: (M,) demo index; step: (M,) action index within the demo.
    """

    obs: torch.Tensor
    chunk: torch.Tensor
    gripper: torch.Tensor
    progress: torch.Tensor
    gripper_now: torch.Tensor
    frame: torch.Tensor
    context: torch.Tensor
    demo: torch.Tensor
    step: torch.Tensor

    def __len__(self) -> int:
        return len(self.obs)


def held_frames(demo: Demo, names: list[str], step: int, skill_start: int, rule: str) -> dict[str, np.ndarray]:
    """World poses (7,) of task frames as the rollout holds them for a chunk starting at ``step``."""
    if rule not in FRAME_RULES:
        raise ValueError(f"unknown frame rule {rule!r}; allowed: {', '.join(FRAME_RULES)}")
    out = {}
    for name in names:
        if name == EE_FRAME:
            out[name] = demo.ee_pose[skill_start]
        elif name in demo.frames:
            out[name] = demo.frames[name][skill_start if rule == "skill_start" else step]
        else:
            raise KeyError(f"frame {name!r} not in the demo; it has {sorted(demo.frames)} and EE")
    return out


def stream_samples(demos: list[Demo], skill: int, frame: str, horizon: int,
                   rule: str = "skill_start", context: tuple[str, ...] = ()) -> StreamSamples:
    """Every action of skill ``skill`` in every demo, as a sample in ``frame``.

    Chunks that run past the skill's end are padded with its last action (progress 1).
    ``context`` names frames whose poses (in ``frame``) join the condition.
    """
    needed = sorted({*base_frames(frame), *(b for c in context for b in base_frames(c))})
    rows: dict[str, list] = {k: [] for k in ("obs", "chunk", "grip", "prog", "now", "demo", "step")}
    held_rows: list[dict[str, np.ndarray]] = []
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
                rows["demo"].append(d_idx)
                rows["step"].append(t)
                held_rows.append(held_frames(demo, needed, t, start, rule))
    if not rows["obs"]:
        raise ValueError(f"no demo has skill {skill}")
    as_t = lambda a, dt=torch.float64: torch.as_tensor(np.asarray(a), dtype=dt)  # noqa: E731
    held = {n: as_t([h[n] for h in held_rows]) for n in needed}
    if not held:
        held = {EE_FRAME: as_t([d.ee_pose[0] for d in demos])[:1].expand(len(rows["obs"]), 7)}
    frame_pose = resolve_frame(frame, held)
    ctx = [g.to_local(resolve_frame(c, held), frame_pose) for c in context]
    M = len(rows["obs"])
    return StreamSamples(
        obs=g.to_local(as_t(rows["obs"]), frame_pose),
        chunk=g.to_local(as_t(rows["chunk"]), frame_pose.unsqueeze(1)),
        gripper=as_t(rows["grip"]), progress=as_t(rows["prog"]), gripper_now=as_t(rows["now"]),
        frame=frame_pose,
        context=torch.stack(ctx, 1) if ctx else torch.zeros(M, 0, 7, dtype=torch.float64),
        demo=as_t(rows["demo"], torch.int64), step=as_t(rows["step"], torch.int64),
    )
