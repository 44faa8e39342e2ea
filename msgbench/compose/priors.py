"""A stream's prior as the composers see it: isotropic Gaussians in the stream's local MODEL units.

:class:`GaussianPrior` is the ``pose`` and ``standard`` prior, :class:`MixturePrior` the
``mixture`` prior (``policy.priors``): M equally likely Gaussian components, one per demo
frame pose. Both draw through ``policy.priors.perturb``, the one prior draw of msgbench,
with the quaternion operations of the caller (``msgbench.geometry`` or ``kernels``).
"""

from __future__ import annotations

import abc
import dataclasses
from types import ModuleType

import torch

from msgbench.geometry import quaternion
from msgbench.policy import rng
from msgbench.policy.priors import perturb
from msgbench.policy.units import Normalizer


class _Isotropic(abc.ABC):
    """Shared by both priors: K draws around means, one std per group."""

    pos_std: float
    rot_std: float
    grip_std: float

    @property
    def dtype(self) -> torch.dtype:
        return self.components().dtype

    @property
    def device(self) -> torch.device:
        return self.components().device

    @abc.abstractmethod
    def components(self) -> torch.Tensor:
        """(B, M, T, 8): the component means (M = 1 for a Gaussian)."""

    @abc.abstractmethod
    def centres(self, K: int, generator: rng.Generator = None) -> torch.Tensor:
        """(B, K' in {1, K}, T, 8): the means the K draws are taken around."""

    def sample(self, K: int, generator: rng.Generator = None, *, quat: ModuleType = quaternion) -> torch.Tensor:
        """(B, K, T, 8) local model-unit draws (a mixture first picks a component per chunk)."""
        mean = self.centres(K, generator)
        eps = rng.randn(mean.shape[0], K, mean.shape[2], 7, generator=generator, dtype=mean.dtype, device=mean.device)
        return perturb(mean, eps, self.pos_std, self.rot_std, self.grip_std, quat=quat)

    def world_std(self, norm: Normalizer) -> torch.Tensor:
        """(3,) float64 stds in world units [pos m, rot rad, gripper] (``policy.units``), on the means' device."""
        std = torch.tensor([self.pos_std, self.rot_std, self.grip_std], dtype=torch.float64, device=self.device)
        return norm.to_world("std", std, linear=slice(0, 1))


@dataclasses.dataclass
class GaussianPrior(_Isotropic):
    """A stream's prior in its own local MODEL units, isotropic per group.

    mean: (B, T, 8) local model-unit state (quaternion = rotation mean), or (B, K, T, 8)
    one mean per particle (a ``pose`` prior centred on each particle's own pose);
    pos_std: model units; rot_std: radians (body frame); grip_std: gripper units.
    """

    mean: torch.Tensor
    pos_std: float
    rot_std: float
    grip_std: float

    def particle_means(self) -> torch.Tensor:
        """(B, K', T, 8): K' = 1 (one mean for every particle) or K (one each)."""
        return self.mean if self.mean.ndim == 4 else self.mean[:, None]

    def components(self) -> torch.Tensor:
        """(B, 1, T, 8): one component (the shared mean)."""
        return self.mean[:, None]

    def centres(self, K: int, generator: rng.Generator = None) -> torch.Tensor:
        return self.particle_means()


@dataclasses.dataclass
class MixturePrior(_Isotropic):
    """The ``mixture`` prior in a stream's local MODEL units: M equally likely Gaussian
    components that share one isotropic std per group.

    means: (B, M, T, 8) component means, local model-unit states (quaternion = rotation
    mean); pos_std: model units; rot_std: radians (body frame); grip_std: gripper units.
    A draw picks one component per chunk, as ``policy.priors.sample_prior`` does, then
    draws from that Gaussian.
    """

    means: torch.Tensor
    pos_std: float
    rot_std: float
    grip_std: float

    def components(self) -> torch.Tensor:
        """(B, M, T, 8)."""
        return self.means

    def pick(self, K: int, generator: rng.Generator = None) -> torch.Tensor:
        """(B, K, T, 8): the mean of one uniformly drawn component per (env, particle)."""
        B, M = self.means.shape[:2]
        if M == 1:  # no index draw: one component then draws exactly as GaussianPrior
            return self.means[:, :1].expand(B, K, *self.means.shape[2:])
        dev = self.means.device
        idx = rng.randint(M, (B, K), generator=generator, device=dev)
        return self.means[torch.arange(B, device=dev)[:, None], idx]

    def centres(self, K: int, generator: rng.Generator = None) -> torch.Tensor:
        return self.pick(K, generator)


__all__ = ["GaussianPrior", "MixturePrior"]
