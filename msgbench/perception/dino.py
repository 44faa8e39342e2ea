"""The ``dino`` backbone: DINOv2 patch features, upsampled to pixels.

The network is msgbench's own torch DINOv2 (:mod:`msgbench.perception.dinov2`): it needs
neither timm nor torchvision nor transformers, only torch and safetensors. Weights come
only from local files, found in this order:

1. the ``weights`` argument (a suite's ``perception: {dino_weights: PATH}``);
2. ``$MSGBENCH_DINO_WEIGHTS``;
3. the default folder ``<msgbench cache>/weights/dinov2-small/``;
4. the Hugging Face cache's copy of ``facebook/dinov2-small``.

A path is a Hugging Face model folder (``config.json`` and ``model.safetensors``, as the
repo ``facebook/dinov2-small`` ships them) or a timm checkpoint file (``model.safetensors``
of ``timm/vit_small_patch14_dinov2.lvd142m``). Nothing is downloaded, and random weights
are used only when asked for by name (``allow_random=True``, for timing).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from msgbench.cache import cache_root

WEIGHTS_ENV = "MSGBENCH_DINO_WEIGHTS"
DEFAULT_FOLDER = "dinov2-small"
HF_REPO = "facebook/dinov2-small"
TIMM_REPO = "timm/vit_small_patch14_dinov2.lvd142m"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class MissingWeightsError(FileNotFoundError):
    """No local DINOv2 weights were found (the message says which files to put where)."""


def default_weights_path() -> Path:
    return cache_root() / "weights" / DEFAULT_FOLDER


def _expected_files(path: Path) -> str:
    return (f"config.json and model.safetensors of the Hugging Face repo {HF_REPO} in the folder {path}, "
            f"or a timm checkpoint file (model.safetensors of {TIMM_REPO})")


def _hf_cached() -> Path | None:
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return None
    hits = [try_to_load_from_cache(repo_id=HF_REPO, filename=f) for f in ("config.json", "model.safetensors")]
    if all(isinstance(h, str) and Path(h).is_file() for h in hits):
        return Path(hits[1]).parent
    return None


def _usable(path: Path) -> bool:
    if path.is_dir():
        return (path / "model.safetensors").is_file() and (path / "config.json").is_file()
    return path.is_file()


def resolve_weights(weights: str | os.PathLike | None = None) -> Path:
    """The local DINOv2 weights: a model folder or a checkpoint file (see the module
    docstring for the search order).

    Raises:
        MissingWeightsError: a named path does not hold the files, or none was found.
    """
    named = weights if weights is not None else os.environ.get(WEIGHTS_ENV) or None
    if named is not None:
        path = Path(named).expanduser()
        if not _usable(path):
            origin = "weights option" if weights is not None else f"${WEIGHTS_ENV}"
            what = ("is a folder without " + " and ".join(f for f in ("config.json", "model.safetensors")
                                                          if not (path / f).is_file())
                    if path.is_dir() else "does not exist")
            raise MissingWeightsError(f"DINOv2 weights: the {origin} names {path}, which {what}. "
                                      f"Expected there: {_expected_files(path)}.")
        return path
    default = default_weights_path()
    if _usable(default):
        return default
    cached = _hf_cached()
    if cached is not None:
        return cached
    raise MissingWeightsError(
        f"DINOv2 weights not found. Put config.json and model.safetensors of the Hugging Face repo {HF_REPO} "
        f"in the folder {default}, or set ${WEIGHTS_ENV} (or a suite's perception: {{dino_weights: PATH}}) to "
        f"such a folder or to a timm checkpoint file (model.safetensors of {TIMM_REPO}). msgbench never "
        f"downloads weights.")


class DinoBackbone:
    """Dense descriptors from a ViT's last-layer patch tokens.

    The image is resized to ``input_size`` (square, a multiple of the patch size) and
    normalised with ImageNet statistics; the patch tokens (prefix tokens dropped) form a
    (C, h, w) map that is bilinearly upsampled to the image's pixels, evaluated at the
    asked pixels, and L2-normalised.

    Args:
        model: a ViT with timm's feature interface, e.g. :class:`~msgbench.perception.dinov2.Dinov2`:
            ``forward_features(x) -> (1, prefix + h * w, C)``, ``num_prefix_tokens`` and
            ``patch_embed.patch_size``.
        input_size: side (pixels) of the network's input.
        random_weights: the model's weights are random (named in ``name``).
        source: where the weights came from (for records).
    """

    def __init__(self, model, input_size: int = 224, random_weights: bool = False, source: str = ""):
        import torch

        self.model = model.eval()
        patch = model.patch_embed.patch_size
        self.patch = int(patch[0] if isinstance(patch, (tuple, list)) else patch)
        if input_size % self.patch:
            raise ValueError(f"input_size must be a multiple of the patch size {self.patch}, got {input_size}")
        self.input_size, self.random_weights, self.source = int(input_size), bool(random_weights), source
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


def load_dino(weights: str | os.PathLike | None = None, input_size: int = 224,
              allow_random: bool = False) -> DinoBackbone:
    """A :class:`DinoBackbone` with local DINOv2 weights.

    Args:
        weights: a model folder or checkpoint file (see :func:`resolve_weights`).
        input_size: side of the network's input (pixels; a multiple of the patch size).
        allow_random: no weights needed; a randomly initialised ViT-S/14 (timing only).

    Raises:
        MissingWeightsError: no weights found (and allow_random is False).
        ValueError: the files hold no supported DINOv2 (the message names the tensor).
    """
    from msgbench.perception.dinov2 import Dinov2Config, load_dinov2, random_dinov2

    if allow_random and weights is None:
        return DinoBackbone(random_dinov2(Dinov2Config()), input_size=input_size, random_weights=True,
                            source="random ViT-S/14")
    path = resolve_weights(weights)
    return DinoBackbone(load_dinov2(path), input_size=input_size, source=str(path))
