"""A policy that replays a recorded demo chunk by chunk (open loop): the rollout's sanity check."""

from __future__ import annotations

import numpy as np
import torch

from msgbench.data.demos import Demo
from msgbench.data.skills import progress, spans
from msgbench.policy.api import EXEC_HORIZON, HORIZON, Chunk, episode_rows


class DemoReplayPolicy:
    """Replays the demo's commanded poses of the rollout's current skill, with its progress.

    Like a trained stream, it knows one skill at a time: chunks are padded with the
    skill's last action, and a skill switch jumps to the next skill's first action.
    It assumes the rollout executes ``exec_horizon`` elements of each chunk. Each episode
    of a batch keeps its own place in the demo.
    """

    def __init__(self, demo: Demo, horizon: int = HORIZON, exec_horizon: int = EXEC_HORIZON):
        self.demo, self.horizon, self.exec_horizon = demo, horizon, exec_horizon
        self.progress = progress(demo.skill)
        self.spans = spans(demo.skill)
        self.reset()

    def reset(self, seeds=None) -> None:
        self.place: dict[int, tuple[int, int]] = {}  # episode -> (skill, demo step)

    def predict(self, ee_pose, held, gripper, *, skill, episodes=None) -> Chunk:
        episodes = episode_rows(episodes, ee_pose.shape[0])
        idx = np.stack([self._next(int(e), int(k)) for e, k in zip(episodes, skill)])
        as_t = lambda a: torch.as_tensor(a, dtype=torch.float64, device=ee_pose.device)  # noqa: E731
        return Chunk(poses=as_t(self.demo.target_pose[idx]), gripper=as_t(self.demo.gripper[idx]),
                     progress=as_t(self.progress[idx]))

    def _next(self, episode: int, skill: int) -> np.ndarray:
        """The demo steps (T_p,) of this episode's next chunk."""
        k = min(skill, len(self.spans) - 1)
        start, end = self.spans[k]
        held, t = self.place.get(episode, (0, 0))
        if k != held:
            t = start
        self.place[episode] = (k, t + self.exec_horizon)
        return np.minimum(np.arange(t, t + self.horizon), end - 1)
