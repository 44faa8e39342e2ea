"""Perception parts with known answers and no simulator: fits, errors, descriptors, DINO plumbing."""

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
from msgbench.perception.fit import kabsch, kabsch_batch, ransac_rigid
from msgbench.perception.match import match, vote
from msgbench.perception.metrics import frame_error
from msgbench.perception.textures import object_texture
from msgbench.perception.vit import StandInViT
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


# ---------------------------------------------------------------- DINO plumbing
# These tests use StandInViT: a tiny, RANDOMLY INITIALISED ViT (no DINO weights exist on
# this machine). They check shapes, upsampling and normalisation, not feature quality.
class _Recorder(StandInViT):
    def forward_features(self, x):
        self.seen = x.clone()
        return super().forward_features(x)


def test_dino_patch_features_are_upsampled_to_pixels_and_normalised():
    vit = StandInViT(patch=8, dim=16, depth=1, heads=2, grid=4)
    bb = DinoBackbone(vit, input_size=32, random_weights=True)
    assert bb.name == "dino (random weights)"
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (32, 32, 3)).astype(np.uint8)
    fmap = bb.feature_map(rgb)
    assert tuple(fmap.shape) == (16, 4, 4)
    # patch (row 1, col 2) spans x in [16, 24), y in [8, 16); its centre (20, 12) is
    # uv = (19.5, 11.5), since pixel uv's centre lies at uv + 0.5
    at_centre = bb.describe(rgb, np.array([[19.5, 11.5]]))[0]
    token = torch.nn.functional.normalize(fmap[:, 1, 2], dim=0).numpy()
    assert np.allclose(at_centre, token, atol=1e-5)
    # halfway between two patch centres: the normalised mean of the two tokens
    mid = bb.describe(rgb, np.array([[15.5, 11.5]]))[0]
    both = torch.nn.functional.normalize(fmap[:, 1, 1] + fmap[:, 1, 2], dim=0).numpy()
    assert np.allclose(mid, both, atol=1e-5)
    dense = bb.describe(rgb, rng.uniform(0, 31, (50, 2)))
    assert dense.shape == (50, 16) and np.allclose(np.linalg.norm(dense, axis=1), 1, atol=1e-5)
    assert bb.describe_reference(rgb, rng.uniform(0, 31, (7, 2))).shape == (1, 7, 16)


def test_dino_input_is_resized_and_imagenet_normalised():
    vit = _Recorder(patch=8, dim=16, depth=1, heads=2, grid=4)
    bb = DinoBackbone(vit, input_size=32, random_weights=True)
    mean = (np.array([0.485, 0.456, 0.406]) * 255).round()
    bb.describe(np.full((48, 64, 3), mean, np.uint8), np.array([[10.0, 10.0]]))
    assert tuple(vit.seen.shape) == (1, 3, 32, 32)
    assert vit.seen.abs().max() < 0.02  # the ImageNet mean colour maps to ~0
    with pytest.raises(ValueError, match="multiple of the patch size"):
        DinoBackbone(vit, input_size=30)


def test_missing_dino_weights_say_which_file_to_place_where(tmp_path, monkeypatch):
    monkeypatch.setenv("MSGBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.delenv("MSGBENCH_DINO_WEIGHTS", raising=False)
    expected = tmp_path / "cache" / "weights" / "vit_small_patch14_dinov2.lvd142m.safetensors"
    with pytest.raises(MissingWeightsError) as err:
        load_dino()  # fails before timm is needed
    msg = str(err.value)
    assert str(expected) in msg and "model.safetensors" in msg and "timm/vit_small_patch14_dinov2.lvd142m" in msg
    assert "MSGBENCH_DINO_WEIGHTS" in msg
    missing = tmp_path / "nowhere.safetensors"
    monkeypatch.setenv("MSGBENCH_DINO_WEIGHTS", str(missing))
    with pytest.raises(MissingWeightsError, match="nowhere.safetensors, which does not exist"):
        resolve_weights()
    expected.parent.mkdir(parents=True)
    expected.write_bytes(b"placeholder")
    monkeypatch.delenv("MSGBENCH_DINO_WEIGHTS")
    assert resolve_weights() == expected  # the default place is found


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
