"""The fused backend: the streams' frame maps batched, the loop in the fields' float32.

What it does differently from ``reference`` (and why it is the same maths):

- Every frame change of F streams is ONE batched matmul. With the frame's rotation R,
  translation p, the quaternion q_f and the stream's normaliser (shift, alpha), the
  world -> model map of a state [pos, quat, gripper] is affine and block-diagonal:
  ``pos_m = R^T (pos - p - R shift) / alpha``, ``quat_m = L(q_f^-1) quat`` (L: left
  quaternion multiplication, linear), gripper unchanged. Its inverse and the velocity
  map ``v_world = blockdiag(alpha R, I_3, 1) v_model`` are precomputed once per call.
- The hot loop runs in the fields' dtype (float32 for trained networks, whose outputs
  are float32 anyway); the world result, weights and diagnostics come back in the
  prior's dtype (float64), mapped from the loop's states in that dtype.
- Rotations use ``kernels`` (a few tensor ops each, no validation in the loop); the
  solver and the random draws are the same for both backends, so both see the same noise.
"""

from __future__ import annotations

import torch

import msgbench.geometry as g
from msgbench.compose import kernels as k
from msgbench.compose.backend import Backend
from msgbench.compose.streams import FrameStream


def supports(streams) -> bool:
    """The fused backend needs FrameStreams whose frames share one batch size B."""
    return all(isinstance(s, FrameStream) for s in streams) and len({s.frame.shape[0] for s in streams}) == 1


def _block(*blocks: torch.Tensor) -> torch.Tensor:
    """Block-diagonal matrices from (B, F, n_i, n_i) blocks."""
    lead = blocks[0].shape[:-2]
    n = sum(b.shape[-1] for b in blocks)
    out = blocks[0].new_zeros(*lead, n, n)
    i = 0
    for b in blocks:
        m = b.shape[-1]
        out[..., i:i + m, i:i + m] = b
        i += m
    return out


def _unit_factors(streams) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each stream's unit rules as numbers, from ``policy.units`` itself: the scale of a
    velocity (alpha, which also scales positions), the model-unit origin in the frame
    (shift) and the logvar offset (2 log alpha); (F,), (F, 3) and (F,), float64."""
    d, dev = torch.float64, streams[0].frame.device
    one, zero = torch.ones(1, dtype=d, device=dev), torch.zeros(1, dtype=d, device=dev)
    alpha = torch.cat([s.norm.to_world("velocity", one, linear=slice(0, 1)) for s in streams])
    shift = torch.stack([s.norm.to_world("position", torch.zeros(3, dtype=d, device=dev)) for s in streams])
    log_a2 = torch.cat([s.norm.to_world("logvar", zero, linear=slice(0, 1)) for s in streams])
    return alpha, shift, log_a2


class FrameMaps:
    """The F streams' world <-> model maps, built once per call in float64.

    ``get`` hands them out transposed for row vectors, shaped (B, 1, 1, F, n, n) so that
    they broadcast over states (B, K, T, F', n) as ``z @ A + c``, in the dtype asked for,
    on the frames' device.
    The unit rules are ``policy.units``', read off its conversions (:func:`_unit_factors`)
    and folded into the matrices; the tests hold this backend equal to the reference.
    """

    def __init__(self, streams: list[FrameStream]):
        d = torch.float64
        frames = torch.stack([s.frame.to(d) for s in streams], dim=1)  # (B, F, 7)
        B, F, dev = *frames.shape[:2], frames.device
        R = g.quat_to_matrix(frames[..., 3:])  # (B, F, 3, 3)
        alpha, shift, log_a2 = _unit_factors(streams)
        alpha = alpha[None, :, None, None]
        shift = shift[None]  # (1, F, 3)
        one = torch.ones(B, F, 1, 1, dtype=d, device=dev)
        eye3 = torch.eye(3, dtype=d, device=dev).expand(B, F, 3, 3)
        L = k.left_matrix(frames[..., 3:])  # q_f * .
        # the world position of the model-unit origin
        origin = frames[..., :3] + (R @ shift.expand(B, F, 3)[..., None])[..., 0]
        zero5 = torch.zeros(B, F, 5, dtype=d, device=dev)
        # column-vector forms, then transposed for rows
        to_world = _block(alpha * R, L, one)
        to_model = _block(R.transpose(-1, -2) / alpha, L.transpose(-1, -2), one)  # L(q^-1) = L(q)^T
        c_world = torch.cat([origin, zero5], -1)
        c_model = -(to_model[..., :3, :3] @ origin[..., None])[..., 0]
        c_model = torch.cat([c_model, zero5], -1)
        self._mats = {
            "to_world": to_world, "c_world": c_world, "to_model": to_model, "c_model": c_model,
            "vel": _block(alpha * R, eye3, one[..., :1, :1]),
            "rot2": R.square(),  # diag(R S R^T) = (R o R) diag(S)
            "src": _block(R[:, :1], torch.eye(4, dtype=d, device=dev).expand(B, 1, 4, 4)),  # source frame, noise
        }
        self.log_a2 = log_a2
        self._cast: dict = {}

    def get(self, name: str, dtype: torch.dtype) -> torch.Tensor:
        """A map, transposed and shaped (B, 1, 1, F, ...) for row vectors, in ``dtype``."""
        key = (name, dtype)
        if key not in self._cast:
            m = self._mats[name]
            m = m.transpose(-1, -2) if m.ndim == 4 else m
            self._cast[key] = m[:, None, None].to(dtype)
        return self._cast[key]

    def affine(self, z: torch.Tensor, name: str) -> torch.Tensor:
        """(B, K, T, F' in {1, F}, 8) states -> (B, K, T, F, 8) through ``to_model`` / ``to_world``."""
        A, c = self.get(name, z.dtype), self.get("c_" + name.split("_")[1], z.dtype)
        return (z.unsqueeze(-2) @ A).squeeze(-2) + c

    def velocity(self, v: torch.Tensor) -> torch.Tensor:
        """(B, K, T, F, 7) model-unit velocities -> world."""
        return (v.unsqueeze(-2) @ self.get("vel", v.dtype)).squeeze(-2)

    def logvar(self, lv: torch.Tensor, streams) -> torch.Tensor:
        """(B, K, T, F, L) model-unit logvars -> world units and frame (``FrameStream.logvar_to_world``)."""
        L = lv.shape[-1]
        if L not in (2, 6):
            raise ValueError(f"stream {streams[0].name}: logvar must have 6 or 2 dims, got {L}")
        lin = lv[..., :3 if L == 6 else 1] + self.log_a2.to(lv.dtype)[:, None]
        if L == 6:
            lin = (lin.exp().unsqueeze(-2) @ self.get("rot2", lv.dtype)).squeeze(-2).log()
        return torch.cat([lin, lv[..., lin.shape[-1]:]], dim=-1)


def _work_dtype(streams) -> torch.dtype:
    """The loop runs in the lowest precision any field computes in (it limits the result anyway)."""
    dtypes = {s.dtype for s in streams}
    return torch.float32 if torch.float32 in dtypes else streams[0].prior.dtype


class FusedBackend(Backend):
    """The backend protocol (``backend``) for FrameStreams of one batch (:func:`supports`):
    frame maps as batched matrices (:class:`FrameMaps`), rotations through ``kernels``."""

    quat = k

    def __init__(self, streams: list[FrameStream]):
        super().__init__(streams, _work_dtype(streams))
        self.maps = FrameMaps(self.streams)

    def to_model(self, Z: torch.Tensor) -> torch.Tensor:
        return self.maps.affine(Z, "to_model")

    def to_world(self, zm: torch.Tensor) -> torch.Tensor:
        return self.maps.affine(zm, "to_world")

    def velocity_to_world(self, v: torch.Tensor) -> torch.Tensor:
        return self.maps.velocity(v)

    def logvar_to_world(self, lv: torch.Tensor) -> torch.Tensor:
        return self.maps.logvar(lv, self.streams)

    def euler(self, z: torch.Tensor, v: torch.Tensor, dt: float) -> torch.Tensor:
        return k.euler(z, v, dt)

    def fixed_left(self, q: torch.Tensor):
        rows = k.left_matrix(q).transpose(-1, -2)  # q * p as one matmul for row vectors p
        return lambda p: (p.unsqueeze(-2) @ rows).squeeze(-2)

    def source_noise(self, scale: torch.Tensor):
        noise = (self.maps.get("src", torch.float64) * scale).to(self.dtype)  # rotate, then scale
        return lambda eps: (eps.unsqueeze(-2) @ noise).squeeze(-2)


__all__ = ["FrameMaps", "FusedBackend", "supports"]
