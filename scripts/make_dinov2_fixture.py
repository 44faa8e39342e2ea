"""Write the DINOv2 golden files of the tests (tests/data/dinov2/), with transformers.

transformers is not a msgbench dependency (it needs tokenizers and regex, compiled
packages that msgbench does not otherwise use): this script is run by hand, once, in an
environment that has it (``pip install --target DIR transformers tokenizers regex``, then
``PYTHONPATH=DIR python scripts/make_dinov2_fixture.py``). It saves two tiny randomly
initialised models with ``save_pretrained`` (the on-disk format of the Hugging Face repos
``facebook/dinov2-*`` and ``facebook/dinov2-with-registers-*``) and the outputs
(``last_hidden_state``) of transformers' own forward pass on fixed inputs, which the tests
compare msgbench's torch DINOv2 against.
"""

from pathlib import Path

import torch
from safetensors.torch import save_file
from transformers import Dinov2Config, Dinov2Model, Dinov2WithRegistersConfig, Dinov2WithRegistersModel

OUT = Path(__file__).resolve().parents[1] / "tests" / "data" / "dinov2"
SIZES = [(32, 32), (48, 48), (40, 56), (16, 16)]  # native, upsampled, non-square, downsampled


def fixed_input(h: int, w: int) -> torch.Tensor:
    """(1, 3, h, w): a deterministic image-like input (the tests rebuild it the same way)."""
    return torch.sin(torch.arange(3 * h * w, dtype=torch.float32) * 0.37).reshape(1, 3, h, w) * 2.0


def main() -> None:
    torch.manual_seed(0)
    for name, model_cls, cfg_cls, extra in [("plain", Dinov2Model, Dinov2Config, {}),
                                            ("registers", Dinov2WithRegistersModel, Dinov2WithRegistersConfig,
                                             {"num_register_tokens": 2})]:
        cfg = cfg_cls(hidden_size=16, num_hidden_layers=2, num_attention_heads=2, patch_size=8, image_size=32,
                      layerscale_value=0.5, **extra)
        model = model_cls(cfg).eval()
        with torch.no_grad():  # layer scales, biases and norms away from their initial values
            for pname, p in model.named_parameters():
                if "lambda1" in pname or "bias" in pname or "norm" in pname:
                    p.add_(0.1 * torch.randn_like(p))
        folder = OUT / name
        model.save_pretrained(folder)
        expected = {}
        for h, w in SIZES:
            x = fixed_input(h, w)
            with torch.no_grad():
                expected[f"output_{h}x{w}"] = model(pixel_values=x).last_hidden_state.contiguous()
        save_file(expected, str(folder / "expected.safetensors"))
        print(folder, sorted(p.name for p in folder.iterdir()))


if __name__ == "__main__":
    main()
