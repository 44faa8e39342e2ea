"""A plain ViT in torch with timm's feature interface, always randomly initialised.

It stands in for timm's DINO ViT where timm cannot be installed: in unit tests of the
``dino`` plumbing (a tiny one) and in latency measurements (ViT-S/14 sizes: the cost of a
forward pass does not depend on the weights). It is never used to estimate frames.
"""

from __future__ import annotations

import torch
from torch import nn


class _PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int):
        super().__init__()
        self.patch_size = (patch, patch)
        self.proj = nn.Conv2d(3, dim, patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x)  # (B, C, h, w)


class StandInViT(nn.Module):
    """ViT: patch embedding, class token, position embedding, pre-norm blocks, final norm.

    Args:
        patch: patch size (pixels). dim, depth, heads: width, blocks, attention heads.
        grid: side of the position embedding's patch grid (resampled for other sizes).
        seed: seeds the random initialisation.
    """

    num_prefix_tokens = 1

    def __init__(self, patch: int = 14, dim: int = 384, depth: int = 12, heads: int = 6, grid: int = 16,
                 seed: int = 0):
        super().__init__()
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.patch_embed = _PatchEmbed(patch, dim)
            self.cls_token = nn.Parameter(0.02 * torch.randn(1, 1, dim))
            self.pos_embed = nn.Parameter(0.02 * torch.randn(1, dim, grid, grid))
            layer = nn.TransformerEncoderLayer(dim, heads, 4 * dim, dropout=0.0, activation="gelu",
                                               batch_first=True, norm_first=True)
            self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
            self.norm = nn.LayerNorm(dim)

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, 1 + (H / patch) * (W / patch), dim) normalised tokens."""
        x = self.patch_embed(x)
        pos = nn.functional.interpolate(self.pos_embed, size=x.shape[-2:], mode="bicubic", align_corners=False)
        x = (x + pos).flatten(2).transpose(1, 2)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], 1)
        return self.norm(self.blocks(x))
