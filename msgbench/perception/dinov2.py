"""DINOv2 in plain torch: the ViT of Oquab et al. (2023), loaded from local files.

No timm, no torchvision, no transformers: the network is a few dozen lines, and its
weights load from either layout that DINOv2 checkpoints are published in:

- a **Hugging Face model folder** (``config.json`` and ``model.safetensors``), as the
  repos ``facebook/dinov2-small`` (``-base``, ``-large``) and
  ``facebook/dinov2-with-registers-*`` ship and as ``transformers``' ``save_pretrained``
  writes it. The parameter names are those of transformers' ``Dinov2Model``
  (``embeddings.*``, ``encoder.layer.<i>.*``, ``layernorm.*``), which this module uses
  as its own.
- a **timm checkpoint** (one ``.safetensors`` file, e.g. ``model.safetensors`` of
  ``timm/vit_small_patch14_dinov2.lvd142m``): ``cls_token``, ``pos_embed``,
  ``patch_embed.proj.*``, ``blocks.<i>.{norm1, attn.qkv, attn.proj, ls1, norm2, mlp, ls2}``
  and ``norm``. Its sizes are read from the tensors' shapes (heads = width / 64, as in
  every DINOv2 model).

The layouts differ in one detail of the forward pass, kept here: the position embedding
is resampled to the input's patch grid with bicubic interpolation, without antialiasing
in transformers' ``Dinov2Model`` and with it in ``Dinov2WithRegistersModel`` and timm.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import torch
from torch import nn

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"


@dataclasses.dataclass(frozen=True)
class Dinov2Config:
    """The sizes of a DINOv2 ViT (field names as in transformers' ``config.json``).

    image_size: the side (pixels) the position embedding was trained for; other sizes are
    resampled. num_register_tokens: 0 for ``dinov2``, 4 for ``dinov2_with_registers``.
    """

    hidden_size: int = 384
    num_hidden_layers: int = 12
    num_attention_heads: int = 6
    patch_size: int = 14
    image_size: int = 518
    mlp_ratio: float = 4.0
    layer_norm_eps: float = 1e-6
    layerscale_value: float = 1.0
    qkv_bias: bool = True
    num_register_tokens: int = 0
    antialias: bool = False  # resampling of the position embedding (timm: True)

    def __post_init__(self):
        if self.hidden_size % self.num_attention_heads:
            raise ValueError(f"hidden_size {self.hidden_size} is not a multiple of num_attention_heads "
                             f"{self.num_attention_heads}")

    @classmethod
    def from_json(cls, path: Path) -> Dinov2Config:
        """Read transformers' ``config.json`` of a ``dinov2`` or ``dinov2_with_registers`` model."""
        raw = json.loads(Path(path).read_text())
        kind = raw.get("model_type")
        if kind not in ("dinov2", "dinov2_with_registers"):
            raise ValueError(f"{path}: model_type is {kind!r}; a DINOv2 backbone needs 'dinov2' or "
                             "'dinov2_with_registers'")
        if raw.get("use_swiglu_ffn"):
            raise ValueError(f"{path}: use_swiglu_ffn (DINOv2 ViT-g) is not supported; use ViT-S, B or L")
        if raw.get("hidden_act", "gelu") != "gelu":
            raise ValueError(f"{path}: hidden_act {raw['hidden_act']!r} is not supported (DINOv2 uses gelu)")
        names = {f.name for f in dataclasses.fields(cls)} - {"antialias"}
        # transformers resamples the position embedding with antialiasing for the register
        # models only
        return cls(**{k: raw[k] for k in names if k in raw}, antialias=kind == "dinov2_with_registers")

    def to_json(self) -> dict:
        """transformers' ``config.json`` fields for this model."""
        out = {k: v for k, v in dataclasses.asdict(self).items() if k != "antialias"}
        kind = "dinov2_with_registers" if self.num_register_tokens else "dinov2"
        if not self.num_register_tokens:
            del out["num_register_tokens"]
        return dict(model_type=kind, architectures=["Dinov2WithRegistersModel" if self.num_register_tokens
                                                    else "Dinov2Model"],
                    hidden_act="gelu", use_swiglu_ffn=False, num_channels=3, **out)


class _PatchEmbeddings(nn.Module):
    def __init__(self, cfg: Dinov2Config):
        super().__init__()
        self.patch_size = (cfg.patch_size, cfg.patch_size)
        self.projection = nn.Conv2d(3, cfg.hidden_size, cfg.patch_size, stride=cfg.patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, h * w, C), rows first."""
        return self.projection(x).flatten(2).transpose(1, 2)


class _Embeddings(nn.Module):
    def __init__(self, cfg: Dinov2Config):
        super().__init__()
        c = cfg.hidden_size
        self.cfg = cfg
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c))
        self.mask_token = nn.Parameter(torch.zeros(1, c))  # pre-training only; kept for the file layout
        if cfg.num_register_tokens:
            self.register_tokens = nn.Parameter(torch.zeros(1, cfg.num_register_tokens, c))
        grid = cfg.image_size // cfg.patch_size
        self.position_embeddings = nn.Parameter(torch.zeros(1, 1 + grid * grid, c))
        self.patch_embeddings = _PatchEmbeddings(cfg)

    def position(self, h: int, w: int) -> torch.Tensor:
        """(1, 1 + h * w, C): the class token's and the patches' embeddings for an h x w grid."""
        pos = self.position_embeddings
        n = pos.shape[1] - 1
        side = int(round(math.sqrt(n)))
        if side * side == h * w and h == w:
            return pos
        grid = pos[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2).float()
        grid = nn.functional.interpolate(grid, size=(h, w), mode="bicubic", align_corners=False,
                                         antialias=self.cfg.antialias).to(pos.dtype)
        return torch.cat([pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)], 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, height, width = x.shape
        p = self.cfg.patch_size
        tokens = self.patch_embeddings(x)
        tokens = torch.cat([self.cls_token.expand(b, -1, -1), tokens], 1)
        tokens = tokens + self.position(height // p, width // p)
        if self.cfg.num_register_tokens:  # after the class token, with no position embedding
            tokens = torch.cat([tokens[:, :1], self.register_tokens.expand(b, -1, -1), tokens[:, 1:]], 1)
        return tokens


class _SelfAttention(nn.Module):
    def __init__(self, cfg: Dinov2Config):
        super().__init__()
        c = cfg.hidden_size
        self.heads = cfg.num_attention_heads
        self.query = nn.Linear(c, c, bias=cfg.qkv_bias)
        self.key = nn.Linear(c, c, bias=cfg.qkv_bias)
        self.value = nn.Linear(c, c, bias=cfg.qkv_bias)


class _Output(nn.Module):
    def __init__(self, cfg: Dinov2Config):
        super().__init__()
        self.dense = nn.Linear(cfg.hidden_size, cfg.hidden_size)


class _Attention(nn.Module):
    def __init__(self, cfg: Dinov2Config):
        super().__init__()
        self.attention = _SelfAttention(cfg)
        self.output = _Output(cfg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = self.attention
        b, n, c = x.shape
        q, k, v = (lin(x).view(b, n, a.heads, c // a.heads).transpose(1, 2) for lin in (a.query, a.key, a.value))
        out = nn.functional.scaled_dot_product_attention(q, k, v)
        return self.output.dense(out.transpose(1, 2).reshape(b, n, c))


class _LayerScale(nn.Module):
    def __init__(self, cfg: Dinov2Config):
        super().__init__()
        self.lambda1 = nn.Parameter(torch.full((cfg.hidden_size,), float(cfg.layerscale_value)))


class _MLP(nn.Module):
    def __init__(self, cfg: Dinov2Config):
        super().__init__()
        hidden = int(cfg.hidden_size * cfg.mlp_ratio)
        self.fc1 = nn.Linear(cfg.hidden_size, hidden)
        self.fc2 = nn.Linear(hidden, cfg.hidden_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(nn.functional.gelu(self.fc1(x)))


class _Layer(nn.Module):
    def __init__(self, cfg: Dinov2Config):
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.hidden_size, eps=cfg.layer_norm_eps)
        self.attention = _Attention(cfg)
        self.layer_scale1 = _LayerScale(cfg)
        self.norm2 = nn.LayerNorm(cfg.hidden_size, eps=cfg.layer_norm_eps)
        self.mlp = _MLP(cfg)
        self.layer_scale2 = _LayerScale(cfg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.layer_scale1.lambda1 * self.attention(self.norm1(x))
        return x + self.layer_scale2.lambda1 * self.mlp(self.norm2(x))


class _Encoder(nn.Module):
    def __init__(self, cfg: Dinov2Config):
        super().__init__()
        self.layer = nn.ModuleList(_Layer(cfg) for _ in range(cfg.num_hidden_layers))


class Dinov2(nn.Module):
    """The DINOv2 ViT, with transformers' parameter names and timm's feature interface.

    ``forward_features(x)`` maps images (B, 3, H, W), ImageNet-normalised, H and W
    multiples of the patch size, to the final-normed tokens (B, prefix + h * w, C):
    the class token, the register tokens, then the patches row by row.
    """

    def __init__(self, cfg: Dinov2Config):
        super().__init__()
        self.config = cfg
        self.embeddings = _Embeddings(cfg)
        self.encoder = _Encoder(cfg)
        self.layernorm = nn.LayerNorm(cfg.hidden_size, eps=cfg.layer_norm_eps)
        self.num_prefix_tokens = 1 + cfg.num_register_tokens

    @property
    def patch_embed(self) -> _PatchEmbeddings:
        """timm's name for the patch embedding (its ``patch_size`` is read)."""
        return self.embeddings.patch_embeddings

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        p = self.config.patch_size
        if x.shape[-2] % p or x.shape[-1] % p:
            raise ValueError(f"image sides {tuple(x.shape[-2:])} must be multiples of the patch size {p}")
        x = self.embeddings(x)
        for layer in self.encoder.layer:
            x = layer(x)
        return self.layernorm(x)

    forward = forward_features

    def state_dict_for_file(self) -> dict[str, torch.Tensor]:
        """The parameters under their file names (transformers' layout), contiguous."""
        return {k: v.detach().contiguous() for k, v in self.state_dict().items()}

    def save_folder(self, folder: Path) -> Path:
        """Write ``config.json`` and ``model.safetensors`` (transformers' layout) to folder."""
        from safetensors.torch import save_file

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / CONFIG_FILE).write_text(json.dumps(self.config.to_json(), indent=2))
        save_file(self.state_dict_for_file(), str(folder / WEIGHTS_FILE), metadata={"format": "pt"})
        return folder


def random_dinov2(cfg: Dinov2Config, seed: int = 0) -> Dinov2:
    """A randomly initialised model (truncated-normal std 0.02 weights, as DINOv2 and
    transformers initialise theirs), for tests and timing."""
    model = Dinov2(cfg)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("lambda1") or name.startswith("layernorm") or ".norm" in name:
                continue
            if name.endswith("bias"):
                p.zero_()
            else:
                p.copy_(torch.randn(p.shape, generator=gen).clamp_(-2, 2) * 0.02)
    return model.eval()


# ---------------------------------------------------------------- timm's layout
_TIMM_BLOCK = re.compile(r"^blocks\.(\d+)\.(.+)$")
_TIMM_BLOCK_NAMES = {
    "norm1.weight": "norm1.weight", "norm1.bias": "norm1.bias",
    "norm2.weight": "norm2.weight", "norm2.bias": "norm2.bias",
    "attn.proj.weight": "attention.output.dense.weight", "attn.proj.bias": "attention.output.dense.bias",
    "ls1.gamma": "layer_scale1.lambda1", "ls2.gamma": "layer_scale2.lambda1",
    "mlp.fc1.weight": "mlp.fc1.weight", "mlp.fc1.bias": "mlp.fc1.bias",
    "mlp.fc2.weight": "mlp.fc2.weight", "mlp.fc2.bias": "mlp.fc2.bias",
}
_TIMM_TOP = {
    "cls_token": "embeddings.cls_token", "pos_embed": "embeddings.position_embeddings",
    "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
    "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
    "norm.weight": "layernorm.weight", "norm.bias": "layernorm.bias",
}


def is_timm_layout(tensors: dict[str, torch.Tensor]) -> bool:
    return "pos_embed" in tensors and any(k.startswith("blocks.") for k in tensors)


def from_timm(tensors: dict[str, torch.Tensor], path: Path | str = "<tensors>") -> tuple[Dinov2Config, dict]:
    """The config and transformers-layout tensors of a timm DINOv2 checkpoint.

    Raises:
        ValueError: the file is not a plain DINOv2 ViT in timm's layout (names what is off).
    """
    if "reg_token" in tensors:
        raise ValueError(f"{path}: timm's register models (reg_token) are not supported; use the Hugging Face "
                         "folder of facebook/dinov2-with-registers-* instead")
    if any(k.startswith("blocks.0.mlp.w12") or k.startswith("blocks.0.mlp.fc1_g") for k in tensors):
        raise ValueError(f"{path}: SwiGLU blocks (DINOv2 ViT-g) are not supported; use ViT-S, B or L")
    out: dict[str, torch.Tensor] = {}
    depth = 0
    for name, t in tensors.items():
        if name in _TIMM_TOP:
            out[_TIMM_TOP[name]] = t
            continue
        m = _TIMM_BLOCK.match(name)
        if m is None:
            if name in ("mask_token", "head.weight", "head.bias"):
                continue
            raise ValueError(f"{path}: unexpected tensor {name!r} for a timm DINOv2 ViT")
        i, rest = int(m.group(1)), m.group(2)
        depth = max(depth, i + 1)
        pre = f"encoder.layer.{i}."
        if rest in ("attn.qkv.weight", "attn.qkv.bias"):
            q, k, v = t.chunk(3, dim=0)
            kind = rest.rsplit(".", 1)[1]
            for part, val in (("query", q), ("key", k), ("value", v)):
                out[f"{pre}attention.attention.{part}.{kind}"] = val.contiguous()
        elif rest in _TIMM_BLOCK_NAMES:
            out[pre + _TIMM_BLOCK_NAMES[rest]] = t
        else:
            raise ValueError(f"{path}: unexpected tensor {name!r} for a timm DINOv2 ViT")
    missing = [k for k in ("cls_token", "pos_embed", "patch_embed.proj.weight") if k not in tensors]
    if missing or depth == 0:
        raise ValueError(f"{path}: not a timm DINOv2 checkpoint (missing {missing or ['blocks.*']})")
    width = int(tensors["cls_token"].shape[-1])
    patch = int(tensors["patch_embed.proj.weight"].shape[-1])
    grid = int(round(math.sqrt(tensors["pos_embed"].shape[1] - 1)))
    hidden = int(tensors["blocks.0.mlp.fc1.weight"].shape[0])
    cfg = Dinov2Config(hidden_size=width, num_hidden_layers=depth, num_attention_heads=max(1, width // 64),
                       patch_size=patch, image_size=grid * patch, mlp_ratio=hidden / width,
                       qkv_bias="blocks.0.attn.qkv.bias" in tensors, antialias=True)
    out.setdefault("embeddings.mask_token", torch.zeros(1, width))
    if "blocks.0.ls1.gamma" not in tensors:  # a DINO (v1) style block without layer scale
        for i in range(depth):
            for s in (1, 2):
                out[f"encoder.layer.{i}.layer_scale{s}.lambda1"] = torch.ones(width)
    return cfg, out


def load_dinov2(path: str | Path) -> Dinov2:
    """A DINOv2 model from a Hugging Face folder (``config.json`` + ``model.safetensors``),
    from such a folder's ``model.safetensors``, or from a timm ``.safetensors`` file.

    Raises:
        FileNotFoundError: the folder lacks one of the two files.
        ValueError: the files do not hold a supported DINOv2 (the message names the tensors).
    """
    from safetensors.torch import load_file

    path = Path(path)
    folder = path if path.is_dir() else path.parent
    weights = path / WEIGHTS_FILE if path.is_dir() else path
    if not weights.is_file():
        raise FileNotFoundError(f"{weights} does not exist")
    tensors = load_file(str(weights))
    if is_timm_layout(tensors):
        cfg, tensors = from_timm(tensors, weights)
    else:
        config = folder / CONFIG_FILE
        if not config.is_file():
            raise FileNotFoundError(f"{config} does not exist: a Hugging Face DINOv2 folder holds {CONFIG_FILE} "
                                    f"beside {WEIGHTS_FILE}")
        cfg = Dinov2Config.from_json(config)
        tensors = {k.removeprefix("dinov2."): v for k, v in tensors.items()}  # a Dinov2Backbone-style prefix
    model = Dinov2(cfg)
    own = model.state_dict_for_file()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(k for k in set(tensors) - set(own) if not k.startswith(("pooler.", "classifier.")))
    if missing or unexpected:
        raise ValueError(f"{weights}: does not match the DINOv2 layout of its config (missing "
                         f"{missing[:5]}{'...' if len(missing) > 5 else ''}; unexpected "
                         f"{unexpected[:5]}{'...' if len(unexpected) > 5 else ''})")
    shapes = [k for k in own if tuple(own[k].shape) != tuple(tensors[k].shape)]
    if shapes:
        k = shapes[0]
        raise ValueError(f"{weights}: tensor {k} has shape {tuple(tensors[k].shape)}, the config says "
                         f"{tuple(own[k].shape)}")
    model.load_state_dict({k: tensors[k].float() for k in own}, strict=False)
    return model.eval()
