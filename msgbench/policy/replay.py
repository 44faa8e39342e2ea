"""A policy that replays a recorded demo chunk by chunk (open loop): the rollout's sanity check."""

from __future__ import annotations

import numpy as np
import torch

from msgbench.data.demos import Demo
from msgbench.data.skills import progress, spans
from msgbench.policy.api import Chunk


class DemoReplayPolicy:
    """Replays the demo's commanded poses of the rollout's current skill, with its progress.

    Like a trained stream, it knows one skill at a time: chunks are padded with the
    skill's last action, and a skill switch jumps to the next skill's first action.
    It assumes the rollout executes ``exec_horizon`` elements of each chunk.
    """

    def __init__(self, demo: Demo, horizon: int = 16, exec_horizon: int = 8):
        self.demo, self.horizon, self.exec_horizon = demo, horizon, exec_horizon
        self.progress = progress(demo.skill)
        self.spans = spans(demo.skill)
        self.reset()

    def reset(self) -> None:
        self.t, self.skill = 0, 0

    def predict(self, ee_pose, frames, gripper, *, skill) -> Chunk:
        k = min(int(skill[0]), len(self.spans) - 1)
        start, end = self.spans[k]
        if k != self.skill:
            self.skill, self.t = k, start
        idx = np.minimum(np.arange(self.t, self.t + self.horizon), end - 1)
        self.t += self.exec_horizon
        as_t = lambda a: torch.as_tensor(a, dtype=torch.float64)[None]  # noqa: E731
        return Chunk(poses=as_t(self.demo.target_pose[idx]), gripper=as_t(self.demo.gripper[idx]),
                     progress=as_t(self.progress[idx]))
