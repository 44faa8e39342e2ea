"""The ``dino`` backbone: a DINO ViT's patch features, upsampled to pixels.

The model is a timm ViT (default ``vit_small_patch14_dinov2.lvd142m``, DINOv2 ViT-S/14;
``vit_small_patch8_224.dino`` is DINO ViT-S/8). Weights come only from local files, in
this order: the ``weights`` argument, ``$MSGBENCH_DINO_WEIGHTS``, the default file
``<msgbench cache>/weights/<arch>.safetensors``, and the Hugging Face cache
(``timm/<arch>``, ``model.safetensors``). Nothing is downloaded, and random weights are
used only when asked for by name (``allow_random=True``, for plumbing tests and timing).

timm is imported only here and only when a model is built. On the CPU torch wheel that
msgbench pins, PyPI's torchvision (which timm imports) fails to load, so timm is not a
dependency: install a timm with a torchvision that matches your torch to use real DINO.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

DEFAULT_ARCH = "vit_small_patch14_dinov2.lvd142m"
WEIGHTS_ENV = "MSGBENCH_DINO_WEIGHTS"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class MissingWeightsError(FileNotFoundError):
    """No local DINO weight file was found (the message says which file to put where)."""


def default_weights_path(arch: str = DEFAULT_ARCH) -> Path:
    from msgbench.data.demos import cache_root

    return cache_root() / "weights" / f"{arch}.safetensors"


def _hf_cached(arch: str) -> Path | None:
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return None
    hit = try_to_load_from_cache(repo_id=f"timm/{arch}", filename="model.safetensors")
    return Path(hit) if isinstance(hit, str) and Path(hit).is_file() else None


def resolve_weights(arch: str = DEFAULT_ARCH, weights: str | os.PathLike | None = None) -> Path:
    """The local weight file for ``arch`` (see the module docstring for the search order).

    Raises:
        MissingWeightsError: a named file does not exist, or no file was found.
    """
    named = weights if weights is not None else os.environ.get(WEIGHTS_ENV) or None
    if named is not None:
        path = Path(named).expanduser()
        if not path.is_file():
            origin = "weights argument" if weights is not None else f"${WEIGHTS_ENV}"
            raise MissingWeightsError(
                f"DINO weights: the {origin} names {path}, which does not exist. Place the timm "
                f"checkpoint of {arch} (model.safetensors from the Hugging Face repo timm/{arch}) there."
            )
        return path
    default = default_weights_path(arch)
    if default.is_file():
        return default
    cached = _hf_cached(arch)
    if cached is not None:
        return cached
    raise MissingWeightsError(
        f"DINO weights for {arch} not found. Place the file model.safetensors of the Hugging Face "
        f"repo timm/{arch} at {default} (or anywhere, and set ${WEIGHTS_ENV} to it, or pass "
        f"weights=PATH), or put it in the Hugging Face cache (~/.cache/huggingface/hub/"
        f"models--timm--{arch}). msgbench never downloads weights and never uses random ones "
        f"unless asked (allow_random=True)."
    )


class DinoBackbone:
    """Dense descriptors from a ViT's last-layer patch tokens.

    The image is resized to ``input_size`` (square, a multiple of the patch size) and
    normalised with ImageNet statistics; the patch tokens (prefix tokens dropped) form a
    (C, h, w) map that is bilinearly upsampled to the image's pixels, evaluated at the
    asked pixels, and L2-normalised.

    Args:
        model: a timm-style ViT: ``forward_features(x) -> (1, prefix + h * w, C)``,
            ``num_prefix_tokens`` and ``patch_embed.patch_size``.
        input_size: side (pixels) of the network's input.
        random_weights: the model's weights are random (named in ``name``).
    """

    def __init__(self, model, input_size: int = 224, random_weights: bool = False, arch: str = DEFAULT_ARCH):
        import torch

        self.model = model.eval()
        patch = model.patch_embed.patch_size
        self.patch = int(patch[0] if isinstance(patch, (tuple, list)) else patch)
        if input_size % self.patch:
            raise ValueError(f"input_size must be a multiple of the patch size {self.patch}, got {input_size}")
        self.input_size, self.random_weights, self.arch = int(input_size), bool(random_weights), arch
        self.name = "dino (random weights)" if random_weights else "dino"
        self._mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)

    def feature_map(self, rgb: np.ndarray):
        """(C, h, w) float32 torch patch features of rgb (H, W, 3) uint8."""
        import torch
        import torch.nn.functional as F

        x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() / 255.0
        x = F.interpolate(x, size=(self.input_size, self.input_size), mode="bilinear", align_corners=False,
                          antialias=True)
        x = (x - self._mean) / self._std
        with torch.no_grad():
            tokens = self.model.forward_features(x)
        side = self.input_size // self.patch
        patches = tokens[0, int(self.model.num_prefix_tokens):]
        if patches.shape[0] != side * side:
            raise RuntimeError(f"expected {side * side} patch tokens, got {patches.shape[0]}")
        return patches.T.reshape(-1, side, side)

    def describe(self, rgb: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """(N, C) unit descriptors at pixels uv (N, 2) (x, y; pixel centres at +0.5)."""
        import torch
        import torch.nn.functional as F

        fmap = self.feature_map(rgb)
        h, w = rgb.shape[:2]
        uv = torch.as_tensor(np.asarray(uv, dtype=np.float32).reshape(-1, 2))
        # align_corners=False: the feature map and the image share their outer edges
        grid = torch.stack([(uv[:, 0] + 0.5) / w * 2 - 1, (uv[:, 1] + 0.5) / h * 2 - 1], -1)
        out = F.grid_sample(fmap[None], grid[None, None], mode="bilinear", padding_mode="border", align_corners=False)
        return F.normalize(out[0, :, 0].T, dim=-1).numpy().astype(np.float32)

    def describe_reference(self, rgb: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """(1, M, C): DINO features need no orientation variants."""
        return self.describe(rgb, uv)[None]


def load_dino(arch: str = DEFAULT_ARCH, weights: str | os.PathLike | None = None, input_size: int = 224,
              allow_random: bool = False) -> DinoBackbone:
    """A :class:`DinoBackbone` with timm's ``arch`` and local weights.

    Args:
        arch: a timm model name with its pretrained tag.
        weights: a local weight file (see :func:`resolve_weights`).
        allow_random: no weight file needed; the model keeps its random initialisation.

    Raises:
        MissingWeightsError: no weight file (and allow_random is False).
        ImportError: timm is not installed (the message says why it is not a dependency).
    """
    path = None if allow_random else resolve_weights(arch, weights)
    try:
        import timm
    except ImportError as err:
        raise ImportError(
            "the dino backbone needs timm (pip install timm==1.0.31) with a torchvision that "
            "imports beside your torch; with msgbench's CPU torch==2.13.0 wheel, PyPI's "
            f"torchvision fails to load, so timm is not installed by default ({err})"
        ) from err
    kwargs = {"num_classes": 0, "dynamic_img_size": True}
    if path is None:
        model = timm.create_model(arch, pretrained=False, **kwargs)
    else:
        model = timm.create_model(arch, pretrained=True, pretrained_cfg_overlay={"file": str(path)}, **kwargs)
    return DinoBackbone(model, input_size=input_size, random_weights=path is None, arch=arch)
