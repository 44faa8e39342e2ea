"""Conditional velocity networks: a 1D temporal conv UNet with FiLM (Diffusion Policy style),
or an MLP. Both map (x (B, T, C_in), t (B,), cond (B, D)) -> (B, T, C_out)."""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F
from torch import nn


@dataclasses.dataclass(frozen=True)
class NetConfig:
    """kind: "unet" or "mlp". down_dims/kernel/groups: UNet; hidden/layers: MLP."""

    kind: str = "unet"
    down_dims: tuple[int, ...] = (64, 128)  # chosen by benchmarks/learning_curve.py (docs/tuning.md, "Training budget")
    kernel: int = 5
    groups: int = 8
    time_dim: int = 64
    hidden: int = 256
    layers: int = 3

    def __post_init__(self) -> None:
        if self.kind not in ("unet", "mlp"):
            raise ValueError(f"net kind must be 'unet' or 'mlp', got {self.kind!r}")


class SinusoidalTime(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(-math.log(10_000.0) * torch.arange(half, device=t.device) / max(half - 1, 1))
        arg = 100.0 * t[:, None] * freq[None]  # t in [0, 1]: spread it like diffusion step indices
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1d(nn.Conv1d):
    """``nn.Conv1d`` whose float64 forward (evaluation) is one matrix product over the
    unfolded windows: about 2x faster policy calls than torch's own float64 convolution on
    the CPU (``benchmarks/conv_gemm.py``), equal to it to about 1e-15, and a row's output
    depends on the rows beside it by rounding alone, as with torch's (about 4e-15 over the
    UNet; ``tests/test_conv_gemm.py``, ``tests/test_batched_eval.py``). Other dtypes
    (float32 training) keep torch's kernel, so training is unchanged; the parameters and
    their names are ``nn.Conv1d``'s, so checkpoints load as before."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype != torch.float64 or self.groups != 1 or self.dilation != (1,) or self.padding_mode != "zeros":
            return super().forward(x)
        (kernel,), (stride,), (pad,) = self.kernel_size, self.stride, self.padding
        windows = F.pad(x, (pad, pad)).unfold(2, kernel, stride)  # (B, C_in, L_out, kernel)
        B, _, L, _ = windows.shape
        out = windows.permute(0, 2, 1, 3).reshape(B * L, -1) @ self.weight.reshape(self.out_channels, -1).T
        if self.bias is not None:
            out = out + self.bias
        return out.reshape(B, L, self.out_channels).transpose(1, 2)


def _conv_block(cin: int, cout: int, kernel: int, groups: int) -> nn.Sequential:
    return nn.Sequential(Conv1d(cin, cout, kernel, padding=kernel // 2),
                         nn.GroupNorm(min(groups, cout), cout), nn.Mish())


class FiLMResBlock(nn.Module):
    """Two conv blocks; the condition scales and shifts the first one's output per channel."""

    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.block1 = _conv_block(cin, cout, kernel, groups)
        self.block2 = _conv_block(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.skip = Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.block2(h * (1 + scale) + bias)
        return h + self.skip(x)


class UNet1D(nn.Module):
    def __init__(self, c_in: int, c_out: int, cond_dim: int, cfg: NetConfig):
        super().__init__()
        self.time = nn.Sequential(SinusoidalTime(cfg.time_dim), nn.Linear(cfg.time_dim, 2 * cfg.time_dim),
                                  nn.Mish(), nn.Linear(2 * cfg.time_dim, cfg.time_dim))
        cd = cfg.time_dim + cond_dim
        dims = [c_in, *cfg.down_dims]
        k, gr = cfg.kernel, cfg.groups
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == len(dims) - 2
            self.down.append(nn.ModuleList([
                FiLMResBlock(a, b, cd, k, gr), FiLMResBlock(b, b, cd, k, gr),
                nn.Identity() if last else Conv1d(b, b, 3, stride=2, padding=1)]))
        mid = dims[-1]
        self.mid = nn.ModuleList([FiLMResBlock(mid, mid, cd, k, gr), FiLMResBlock(mid, mid, cd, k, gr)])
        self.up = nn.ModuleList()
        rev = list(reversed(dims[1:]))
        for i, (a, b) in enumerate(zip(rev[:-1], rev[1:])):
            self.up.append(nn.ModuleList([
                FiLMResBlock(2 * a, b, cd, k, gr), FiLMResBlock(b, b, cd, k, gr),
                nn.ConvTranspose1d(b, b, 4, stride=2, padding=1)]))
        first = cfg.down_dims[0]
        self.final = nn.Sequential(_conv_block(first, first, k, gr), Conv1d(first, c_out, 1))

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = torch.cat([self.time(t), cond], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            h = res2(res1(h, c), c)
            skips.append(h)
            h = down(h)
        for res in self.mid:
            h = res(h, c)
        for res1, res2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(res2(res1(h, c), c))
        return self.final(h).transpose(1, 2)


class MLP(nn.Module):
    def __init__(self, c_in: int, c_out: int, cond_dim: int, cfg: NetConfig, horizon: int):
        super().__init__()
        self.time = SinusoidalTime(cfg.time_dim)
        self.shape = (horizon, c_out)
        layers, width = [], horizon * c_in + cfg.time_dim + cond_dim
        for _ in range(cfg.layers):
            layers += [nn.Linear(width, cfg.hidden), nn.Mish()]
            width = cfg.hidden
        layers.append(nn.Linear(width, horizon * c_out))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = torch.cat([x.flatten(1), self.time(t), cond], dim=-1)
        return self.net(h).reshape(-1, *self.shape)


def build_network(cfg: NetConfig, c_in: int, c_out: int, cond_dim: int, horizon: int) -> nn.Module:
    if cfg.kind == "unet":
        if horizon % (2 ** (len(cfg.down_dims) - 1)):
            raise ValueError(f"horizon {horizon} must be divisible by 2^(len(down_dims)-1) for the UNet")
        return UNet1D(c_in, c_out, cond_dim, cfg)
    return MLP(c_in, c_out, cond_dim, cfg, horizon)
