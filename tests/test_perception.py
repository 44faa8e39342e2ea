"""Perception parts with known answers and no simulator: fits, errors, descriptors, DINOv2."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from msgbench.perception.backbones import SiftBackbone, make_backbone
from msgbench.perception.dino import (
    DinoBackbone,
    MissingWeightsError,
    load_dino,
    resolve_weights,
)
from msgbench.perception.dinov2 import Dinov2, Dinov2Config, load_dinov2, random_dinov2
from msgbench.perception.fit import kabsch, kabsch_batch, ransac_rigid
from msgbench.perception.match import match, vote
from msgbench.perception.metrics import frame_error
from msgbench.tasks.textures import object_texture
from msgbench.tasks.variation import Variation


def _pose(rot: Rotation, t) -> np.ndarray:
    return np.concatenate([t, rot.as_quat(scalar_first=True)])


def test_kabsch_single_and_batched_recover_an_exact_transform():
    rng = np.random.default_rng(0)
    rot, t = Rotation.from_rotvec([0.3, -1.2, 0.5]), np.array([0.1, -0.2, 0.05])
    local = rng.uniform(-0.03, 0.03, (20, 3))
    world = rot.apply(local) + t
    r, tt = kabsch(local, world)
    assert (r.inv() * rot).magnitude() < 1e-9 and np.allclose(tt, t, atol=1e-12)
    rb, tb = kabsch_batch(np.stack([local[:3], local[5:8]]), np.stack([world[:3], world[5:8]]))
    assert np.allclose(rb, rot.as_matrix()[None], atol=1e-9) and np.allclose(tb, t[None], atol=1e-9)


@pytest.mark.parametrize("outlier_fraction", [0.3, 0.7])
def test_ransac_recovers_a_known_transform_among_outliers(outlier_fraction):
    rng = np.random.default_rng(1)
    rot, t = Rotation.from_euler("xyz", [0.4, -0.2, 2.5]), np.array([0.05, 0.1, 0.02])
    n = 100
    local = rng.uniform(-0.02, 0.02, (n, 3))
    world = rot.apply(local) + t + rng.normal(0, 0.0005, (n, 3))  # 0.5 mm noise
    bad = rng.random(n) < outlier_fraction
    world[bad] = rng.uniform(-0.3, 0.3, (int(bad.sum()), 3))  # matches to anywhere in the scene
    fit = ransac_rigid(local, world, threshold=0.004)
    pos_cm, rot_deg = frame_error(fit.pose(), _pose(rot, t))
    assert pos_cm < 0.1 and rot_deg < 1.0  # 1 mm, 1 degree
    assert (fit.inliers == ~bad).mean() > 0.97
    assert fit.rmse < 0.0015


def test_ransac_returns_none_without_a_rigid_triplet():
    rng = np.random.default_rng(2)
    assert ransac_rigid(rng.uniform(size=(2, 3)), rng.uniform(size=(2, 3))) is None
    local, world = rng.uniform(-0.02, 0.02, (30, 3)), rng.uniform(-1, 1, (30, 3))  # pure noise
    fit = ransac_rigid(local, world, threshold=0.002)
    assert fit is None or fit.n_inliers <= 4


def test_frame_error_up_to_symmetry_known_answers():
    gt = _pose(Rotation.from_rotvec([0, 0, 0.3]), [0.1, 0.0, 0.02])
    quarter = _pose(Rotation.from_rotvec([0, 0, 0.3]) * Rotation.from_rotvec([0, 0, np.pi / 2]), [0.1, 0.03, 0.06])
    pos, rot = frame_error(quarter, gt)
    assert pos == pytest.approx(5.0) and rot == pytest.approx(90.0)
    assert frame_error(quarter, gt, "O")[1] == pytest.approx(0.0, abs=1e-6)  # a cube's symmetry
    assert frame_error(quarter, gt, "C4")[1] == pytest.approx(0.0, abs=1e-6)
    assert frame_error(quarter, gt, "C2")[1] == pytest.approx(90.0)
    tilt = _pose(Rotation.from_rotvec([0, 0, 0.3]) * Rotation.from_rotvec([0.2, 0, 0]), [0.1, 0.0, 0.02])
    assert frame_error(tilt, gt, "O")[1] == pytest.approx(np.degrees(0.2))
    # batched, and a near-identical pair gives 0 rather than NaN
    p, r = frame_error(np.stack([gt, quarter]), gt)
    assert p.shape == (2,) and r[0] == pytest.approx(0.0, abs=1e-6) and np.isfinite(r).all()


def test_sift_reference_orientation_vote_finds_the_rotation():
    rgb = object_texture(seed=3)[:, :, :3]  # a textured image, 192 x 256
    rgb = np.ascontiguousarray(rgb[:128, 64:192])
    turned = np.ascontiguousarray(np.rot90(rgb, k=1))  # 90 degrees counter-clockwise
    bb = SiftBackbone(size=6.0, orientations=12)
    c = 63.5
    uv = np.stack(np.meshgrid(np.arange(40, 88, 4), np.arange(40, 88, 4)), -1).reshape(-1, 2).astype(float)
    ref = bb.describe_reference(rgb, uv)
    assert ref.shape == (12, len(uv), 130) and np.allclose(np.linalg.norm(ref, axis=-1), 1, atol=1e-5)
    # the same points in the turned image: (x, y) -> (y, W - 1 - x)
    uv_turned = np.stack([uv[:, 1], 2 * c - uv[:, 0]], -1)
    query = bb.describe(turned, uv_turned)
    best = vote(ref, query, top=1)[0]
    assert best in (2, 3, 4)  # 90 degrees is variant 3 (30-degree steps); neighbours tolerated
    m = match(ref, query, best, min_score=0.5)
    assert len(m) > 0.6 * len(uv) and (m.ref == m.query).mean() > 0.9


def test_make_backbone_rejects_unknown_names():
    with pytest.raises(ValueError, match="sift, dino"):
        make_backbone("resnet")


# ---------------------------------------------------------------- DINOv2
# tests/data/dinov2/ holds two tiny randomly initialised models saved by transformers'
# save_pretrained (the format of facebook/dinov2-*), with transformers' own outputs on fixed
# inputs: scripts/make_dinov2_fixture.py wrote them. Everything else writes its tiny random
# models locally, in the same format, with Dinov2.save_folder.
FIXTURES = Path(__file__).parent / "data" / "dinov2"
TINY = Dinov2Config(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, patch_size=8, image_size=32)


def _fixed_input(h, w):  # as in scripts/make_dinov2_fixture.py
    return torch.sin(torch.arange(3 * h * w, dtype=torch.float32) * 0.37).reshape(1, 3, h, w) * 2.0


@pytest.mark.parametrize("name", ["plain", "registers"])
def test_dinov2_matches_transformers_outputs(name):
    from safetensors.torch import load_file

    model = load_dinov2(FIXTURES / name)
    assert model.num_prefix_tokens == (1 if name == "plain" else 3)
    expected = load_file(str(FIXTURES / name / "expected.safetensors"))
    assert len(expected) == 4
    for key, want in expected.items():
        h, w = map(int, key.removeprefix("output_").split("x"))
        with torch.no_grad():
            got = model.forward_features(_fixed_input(h, w))
        assert got.shape == want.shape == (1, model.num_prefix_tokens + (h // 8) * (w // 8), 16)
        assert torch.allclose(got, want, atol=1e-5), (key, float((got - want).abs().max()))


def _to_timm(tensors):
    """transformers' DINOv2 names -> timm's (qkv fused), as timm's checkpoints have them."""
    out = {"cls_token": tensors["embeddings.cls_token"], "pos_embed": tensors["embeddings.position_embeddings"],
           "patch_embed.proj.weight": tensors["embeddings.patch_embeddings.projection.weight"],
           "patch_embed.proj.bias": tensors["embeddings.patch_embeddings.projection.bias"],
           "norm.weight": tensors["layernorm.weight"], "norm.bias": tensors["layernorm.bias"]}
    depth = 1 + max(int(k.split(".")[2]) for k in tensors if k.startswith("encoder.layer."))
    for i in range(depth):
        e, b = f"encoder.layer.{i}.", f"blocks.{i}."
        for kind in ("weight", "bias"):
            out[b + "attn.qkv." + kind] = torch.cat([tensors[f"{e}attention.attention.{p}.{kind}"]
                                                     for p in ("query", "key", "value")])
            out[b + "attn.proj." + kind] = tensors[f"{e}attention.output.dense.{kind}"]
            for n in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
                out[b + f"{n}.{kind}"] = tensors[f"{e}{n}.{kind}"]
        out[b + "ls1.gamma"] = tensors[e + "layer_scale1.lambda1"]
        out[b + "ls2.gamma"] = tensors[e + "layer_scale2.lambda1"]
    return out


def test_dinov2_loads_timm_checkpoints(tmp_path):
    from safetensors.torch import load_file, save_file

    path = tmp_path / "model.safetensors"  # a timm repo's file, alone: no config.json
    save_file(_to_timm(load_file(str(FIXTURES / "plain" / "model.safetensors"))), str(path))
    model = load_dinov2(path)
    cfg = model.config
    assert (cfg.hidden_size, cfg.num_hidden_layers, cfg.patch_size, cfg.image_size, cfg.mlp_ratio) == (16, 2, 8, 32, 4)
    assert cfg.antialias  # timm resamples the position embedding with antialiasing
    want = load_file(str(FIXTURES / "plain" / "expected.safetensors"))["output_32x32"]  # native size: no resampling
    with torch.no_grad():
        got = model.forward_features(_fixed_input(32, 32))
    # heads are width / 64 for every real DINOv2; this tiny one has 2 heads of 8, so timm's
    # inferred single head differs: compare through the config with the right head count
    fixed = Dinov2(dataclasses.replace(cfg, num_attention_heads=2))
    fixed.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert torch.allclose(fixed.forward_features(_fixed_input(32, 32)), want, atol=1e-5)
    assert got.shape == want.shape


def test_dinov2_rejects_files_that_do_not_fit(tmp_path):
    from safetensors.torch import load_file, save_file

    folder = random_dinov2(TINY).save_folder(tmp_path / "m")
    tensors = load_file(str(folder / "model.safetensors"))
    tensors["layernorm.weight"] = torch.ones(8)
    save_file(tensors, str(folder / "model.safetensors"))
    with pytest.raises(ValueError, match=r"tensor layernorm.weight has shape \(8,\), the config says \(16,\)"):
        load_dinov2(folder)
    (folder / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match="config.json does not exist"):
        load_dinov2(folder)


@pytest.fixture
def tiny_folder(tmp_path):
    """A tiny randomly initialised DINOv2 written locally in facebook/dinov2-small's format."""
    return random_dinov2(TINY, seed=1).save_folder(tmp_path / "dinov2-tiny")


def test_dino_backbone_end_to_end_on_a_local_model_folder(tiny_folder, monkeypatch):
    assert sorted(p.name for p in tiny_folder.iterdir()) == ["config.json", "model.safetensors"]
    bb = make_backbone("dino", weights=str(tiny_folder), input_size=32)
    assert bb.name == "dino" and bb.source == str(tiny_folder) and isinstance(bb.model, Dinov2)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (48, 64, 3)).astype(np.uint8)
    fmap = bb.feature_map(rgb)
    assert tuple(fmap.shape) == (16, 4, 4)
    dense = bb.describe(rgb, rng.uniform(0, 47, (50, 2)))
    assert dense.shape == (50, 16) and dense.dtype == np.float32
    assert np.allclose(np.linalg.norm(dense, axis=1), 1, atol=1e-5)
    assert bb.describe_reference(rgb, rng.uniform(0, 47, (7, 2))).shape == (1, 7, 16)
    # the matching path: a shifted copy of the image matches its own pixels back
    uv = np.stack(np.meshgrid(np.arange(8, 40, 8) + 3.5, np.arange(8, 40, 8) + 3.5), -1).reshape(-1, 2)
    ref = bb.describe_reference(rgb, uv)
    m = match(ref, bb.describe(rgb, uv), 0, min_score=0.0)
    assert len(m) == len(uv) and (m.ref == m.query).all()
    # the same model through the environment variable
    monkeypatch.setenv("MSGBENCH_DINO_WEIGHTS", str(tiny_folder))
    again = load_dino(input_size=32)
    assert np.array_equal(again.describe(rgb, uv), bb.describe(rgb, uv))


def test_dino_patch_features_are_upsampled_to_pixels():
    bb = DinoBackbone(random_dinov2(TINY), input_size=32)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (32, 32, 3)).astype(np.uint8)
    fmap = bb.feature_map(rgb)
    # patch (row 1, col 2) spans x in [16, 24), y in [8, 16); its centre (20, 12) is
    # uv = (19.5, 11.5), since pixel uv's centre lies at uv + 0.5
    at_centre = bb.describe(rgb, np.array([[19.5, 11.5]]))[0]
    token = torch.nn.functional.normalize(fmap[:, 1, 2], dim=0).numpy()
    assert np.allclose(at_centre, token, atol=1e-5)
    # halfway between two patch centres: the normalised mean of the two tokens
    mid = bb.describe(rgb, np.array([[15.5, 11.5]]))[0]
    both = torch.nn.functional.normalize(fmap[:, 1, 1] + fmap[:, 1, 2], dim=0).numpy()
    assert np.allclose(mid, both, atol=1e-5)


def test_dino_input_is_resized_and_imagenet_normalised():
    model = random_dinov2(TINY)
    seen = []
    model.embeddings.register_forward_pre_hook(lambda mod, args: seen.append(args[0].clone()))
    bb = DinoBackbone(model, input_size=32)
    mean = (np.array([0.485, 0.456, 0.406]) * 255).round()
    bb.describe(np.full((48, 64, 3), mean, np.uint8), np.array([[10.0, 10.0]]))
    assert tuple(seen[0].shape) == (1, 3, 32, 32)
    assert seen[0].abs().max() < 0.02  # the ImageNet mean colour maps to ~0
    with pytest.raises(ValueError, match="multiple of the patch size"):
        DinoBackbone(model, input_size=30)


def test_missing_dino_weights_name_the_path_and_the_files(tmp_path, monkeypatch, tiny_folder):
    monkeypatch.setenv("MSGBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.delenv("MSGBENCH_DINO_WEIGHTS", raising=False)
    expected = tmp_path / "cache" / "weights" / "dinov2-small"
    with pytest.raises(MissingWeightsError) as err:
        load_dino()
    msg = str(err.value)
    assert f"in the folder {expected}" in msg and "config.json and model.safetensors" in msg
    assert "facebook/dinov2-small" in msg and "MSGBENCH_DINO_WEIGHTS" in msg and "dino_weights" in msg
    missing = tmp_path / "nowhere"
    monkeypatch.setenv("MSGBENCH_DINO_WEIGHTS", str(missing))
    with pytest.raises(MissingWeightsError, match=f"names {missing}, which does not exist. Expected there: "
                                                  "config.json and model.safetensors"):
        resolve_weights()
    half = tmp_path / "half"
    half.mkdir()
    (half / "config.json").write_text("{}")
    with pytest.raises(MissingWeightsError, match="weights option names .*half, which is a folder without "
                                                  "model.safetensors"):
        resolve_weights(half)
    monkeypatch.delenv("MSGBENCH_DINO_WEIGHTS")
    tiny_folder.rename(expected.parent.mkdir(parents=True) or expected)
    assert resolve_weights() == expected  # the default place is found


def test_dino_needs_neither_timm_nor_torchvision_nor_transformers(tiny_folder):
    import subprocess
    import sys

    code = ("import sys; from msgbench.perception.dino import load_dino; import numpy as np;"
            f"bb = load_dino({str(tiny_folder)!r}, input_size=32);"
            "bb.describe(np.zeros((32, 32, 3), np.uint8), np.array([[4.0, 4.0]]));"
            "print(','.join(m for m in ('timm', 'torchvision', 'transformers') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == ""


def test_scene_variation_options_are_validated():
    assert Variation.from_options({"textured": True, "clutter": 3}).changes_scene
    assert not Variation().changes_scene
    with pytest.raises(ValueError, match="clutter must be an integer >= 0"):
        Variation(clutter=-1)
    with pytest.raises(ValueError, match="instance must be an integer >= 0"):
        Variation(instance=1.5)
    with pytest.raises(ValueError, match="textured must be true or false"):
        Variation(textured=1)
    with pytest.raises(ValueError, match="allowed: spawn_scale, object_scale, textured"):
        Variation.from_options({"clutter_count": 2})
