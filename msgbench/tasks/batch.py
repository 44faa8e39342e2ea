"""B ManiSkill episodes behind one interface: what the rollout loop drives.

- :class:`CpuEnvs`: B single-scene envs (``physx_cpu``) in this process. Only the envs
  still running step; an ended env is left as it was, so its record stays frozen.
- :class:`GpuEnvs`: one ManiSkill env with ``num_envs=B`` (``physx_cuda``), B sub-scenes
  stepped together; ended envs get a hold action and their records stay frozen.

Why not gymnasium's ``SyncVectorEnv`` or ManiSkill's ``CPUGymWrapper``: both step every
sub-env and reset ended ones (autoreset); the loop needs ended envs left untouched, and it
reads poses from each sub-env's actors and links (``env.unwrapped``), not from
observations. What is needed is this small class: reset with B seeds, step with (B, A)
actions and a mask, and readers mapped over the sub-envs.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Callable, Iterator, Sequence

import torch

Reader = Callable[..., torch.Tensor]  # env -> (n, 7) world poses of its n sub-scenes


@contextlib.contextmanager
def scene_builds() -> Iterator[None]:
    """Around building ManiSkill scenes (making envs, ``reconfigure`` resets) and closing
    them: ManiSkill calls ``gc.collect()`` for every scene it builds or clears, which scans
    every live Python object and was 60 % of making an env. Freezing what is alive first
    limits those collections to the new objects (measured: 0.34 -> 0.10 s an env, 0.29 ->
    0.07 s a reconfigure, 10 StackCube envs; 0.60 -> 0.06 s closing one beside 2 million
    live objects). Unfrozen afterwards, so later collections see everything again."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


class CpuEnvs:
    """B single-scene envs; row b is ``envs[b]``.

    Args:
        envs: gym envs made by :func:`msgbench.tasks.env.make_env` (``num_envs`` 1 each).
    """

    device = torch.device("cpu")

    def __init__(self, envs: Sequence):
        if not envs:
            raise ValueError("CpuEnvs needs at least one env")
        self.envs = list(envs)

    @property
    def num_envs(self) -> int:
        return len(self.envs)

    def locate(self, row: int):
        """(env, index in it) of batch row ``row``."""
        return self.envs[row], 0

    def reset(self, seeds: Sequence[int]) -> None:
        """Reset env b with seeds[b]. An env that has run an episode is rebuilt (ManiSkill's
        ``reconfigure``): a plain reset keeps PhysX state of the last episode, and the same
        seed then gives another episode (measured: 2 of 8 PickCube episodes left a fresh
        env's trajectory within 20 steps). A fresh scene costs about 0.07 s (``scene_builds``)."""
        self._check(len(seeds), "seeds")
        stepped = [bool(torch.as_tensor(env.unwrapped.elapsed_steps).reshape(-1)[0] > 0) for env in self.envs]
        with scene_builds() if any(stepped) else contextlib.nullcontext():
            for env, seed, used in zip(self.envs, seeds, stepped):
                env.reset(seed=int(seed), options=dict(reconfigure=True) if used else None)

    def step(self, actions: torch.Tensor, active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Step the active envs with actions (B, A) float32; active: (B,) bool.

        Returns (success, truncated), each (B,) bool, False for envs that did not step:
        ManiSkill's own ``info["success"]``, and the env's own time limit.
        """
        self._check(actions.shape[0], "actions")
        success = torch.zeros(self.num_envs, dtype=torch.bool)
        truncated = torch.zeros(self.num_envs, dtype=torch.bool)
        for b in torch.nonzero(active).flatten().tolist():
            _, _, _, trunc, info = self.envs[b].step(actions[b:b + 1])
            success[b] = bool(torch.as_tensor(info["success"]).reshape(-1)[0])
            truncated[b] = bool(torch.as_tensor(trunc).reshape(-1)[0])
        return success, truncated

    def read(self, reader: Reader, rows: Sequence[int] | None = None) -> torch.Tensor:
        """reader(env) of every row (or of ``rows``): (B or len(rows), 7)."""
        envs = self.envs if rows is None else [self.envs[int(r)] for r in rows]
        return torch.cat([reader(env) for env in envs], 0)

    def close(self) -> None:
        # closing clears each scene with the same gc.collect as a build: unfrozen, it scans the
        # whole process for every env (about 0.2 s each in an evaluation worker)
        with scene_builds():
            for env in self.envs:
                env.close()

    def _check(self, n: int, what: str) -> None:
        if n != self.num_envs:
            raise ValueError(f"{what}: {n} rows for {self.num_envs} envs")


class GpuEnvs:
    """One env with ``num_envs=B`` sub-scenes (``sim_backend="physx_cuda"``); row b is
    sub-scene b. Every sub-scene steps at once; ended rows are held where they are."""

    def __init__(self, env):
        self.env = env
        self._last: torch.Tensor | None = None  # the last actions, held by ended rows
        self.device = torch.device(str(getattr(env.unwrapped, "device", "cuda")))

    @property
    def num_envs(self) -> int:
        return int(self.env.unwrapped.num_envs)

    def locate(self, row: int):
        return self.env, int(row)

    def reset(self, seeds: Sequence[int]) -> None:
        if len(seeds) != self.num_envs:
            raise ValueError(f"seeds: {len(seeds)} for {self.num_envs} envs")
        self.env.reset(seed=[int(s) for s in seeds])
        self._last: torch.Tensor | None = None

    def step(self, actions: torch.Tensor, active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self._last is not None:  # ended rows repeat their last action (a pd_ee_pose hold)
            actions = torch.where(active[:, None], actions, self._last)
        self._last = actions.clone()
        _, _, _, trunc, info = self.env.step(actions.to(self.device))
        success = torch.as_tensor(info["success"]).reshape(-1).bool().cpu() & active
        truncated = torch.as_tensor(trunc).reshape(-1).bool().cpu() & active
        return success, truncated

    def read(self, reader: Reader, rows: Sequence[int] | None = None) -> torch.Tensor:
        out = reader(self.env).cpu()
        return out if rows is None else out[torch.as_tensor(list(rows), dtype=torch.long)]

    def close(self) -> None:
        self.env.close()


def as_batch(env):
    """``env`` as a batch: a CpuEnvs/GpuEnvs as it is; a plain env as a batch of its sub-scenes."""
    if isinstance(env, (CpuEnvs, GpuEnvs)):
        return env
    if int(getattr(env.unwrapped, "num_envs", 1)) > 1:
        return GpuEnvs(env)
    return CpuEnvs([env])
