"""Perception in real rendered ManiSkill scenes (CPU rendering through lavapipe)."""

import numpy as np
import pytest
import torch

from msgbench.perception.camera import CameraConfig, capture, warm_renderer
from msgbench.perception.metrics import frame_error
from msgbench.perception.source import KeypointFrameSource
from msgbench.tasks.env import make_env
from msgbench.tasks.registry import get_task

pytestmark = [pytest.mark.slow, pytest.mark.sim]

CAMERA = CameraConfig()
SCENE_SEEDS = tuple(range(1000, 1008))  # resets the reference demo (seed 0) never saw
MIN_ACCEPTED = 6  # of 8 scenes per frame: the rest may be declined (occluded by the gripper)


@pytest.fixture(scope="module", autouse=True)
def renderer():
    """One render system for the module: shaders compile once, not once per env."""
    return warm_renderer()


@pytest.fixture(scope="module")
def stack_demos(demo_cache):
    from msgbench.tasks.recording import get_demos

    return get_demos(get_task("StackCube"), 1, 0, root=demo_cache)


@pytest.fixture(scope="module")
def sources(pick_demos, stack_demos):
    """SIFT frame sources, references from each task's first demo's first frame."""
    return {
        "PickCube": KeypointFrameSource.from_demo(get_task("PickCube"), pick_demos.demos[0], "sift", camera=CAMERA),
        "StackCube": KeypointFrameSource.from_demo(get_task("StackCube"), stack_demos.demos[0], "sift", camera=CAMERA),
    }


@pytest.mark.parametrize("task", ["PickCube", "StackCube"])
def test_sift_frames_match_ground_truth_on_known_scenes(sources, task):
    """Every accepted estimate is within 1.5 cm and 10 degrees (textured: no symmetry), and
    most scenes are accepted; a declined one is marked low_confidence, never "estimate"."""
    spec, source = get_task(task), sources[task]
    assert set(source.references) == ({"cube"} if task == "PickCube" else {"cubeA", "cubeB"})  # goal: not an object
    accepted = {name: 0 for name in source.references}
    env = make_env(spec, variation={"textured": True}, **CAMERA.env_kwargs())
    try:
        for seed in SCENE_SEEDS:
            env.reset(seed=seed)
            source.reset(env, spec)
            names = list(spec.frame_readers)
            est = source.read(env, names)
            record = source.diagnostics[-1]
            for name in names:
                assert est[name].shape == (1, 7) and est[name].dtype == torch.float64
                gt = spec.frame_readers[name](env)[0].numpy()
                if name not in source.references:
                    assert record["frames"][name][0]["source"] == "ground_truth"
                    assert np.allclose(est[name][0].numpy(), gt)
                    continue
                info = record["frames"][name][0]
                assert info["source"] in ("estimate", "low_confidence")  # no last good frame yet
                if info["source"] == "estimate":
                    accepted[name] += 1
                    pos_cm, rot_deg = frame_error(est[name][0].numpy(), gt)
                    assert pos_cm < 1.5 and rot_deg < 10.0, (seed, name, pos_cm, rot_deg, info)
    finally:
        env.close()
    assert all(n >= MIN_ACCEPTED for n in accepted.values()), accepted
    if task == "PickCube":
        assert accepted["cube"] == len(SCENE_SEEDS)


def test_failed_matching_falls_back_to_the_last_good_frame(sources):
    spec, source = get_task("PickCube"), sources["PickCube"]
    env = make_env(spec, variation={"textured": True}, **CAMERA.env_kwargs())
    try:
        env.reset(seed=SCENE_SEEDS[0])
        source.reset(env, spec)
        good = source.read(env, ["cube"])["cube"]
        assert source.diagnostics[-1]["frames"]["cube"][0]["source"] == "estimate"
        from mani_skill.utils.structs.pose import Pose

        env.unwrapped.cube.set_pose(Pose.create_from_pq(torch.tensor([[2.0, 2.0, 0.02]])))  # out of view
        again = source.read(env, ["cube"])["cube"]
        record = source.diagnostics[-1]["frames"]["cube"][0]
        assert record["source"] == "fallback"
        assert torch.equal(again, good)
    finally:
        env.close()


def test_the_source_plugs_into_the_rollout(sources, pick_demos):
    from msgbench.policy.replay import DemoReplayPolicy
    from msgbench.tasks.rollout import RolloutConfig, run_episode

    spec, source = get_task("PickCube"), sources["PickCube"]
    demo = pick_demos.demos[1]
    env = make_env(spec, variation={"textured": True}, **CAMERA.env_kwargs())
    try:
        ep = run_episode(spec, env, DemoReplayPolicy(demo), demo.seed, RolloutConfig(stop_on_success=True),
                         frame_source=source)
    finally:
        env.close()
    assert ep.success
    assert len(source.diagnostics) == 2  # one read at the start, one at the skill switch: not per step
    first = source.diagnostics[0]
    assert first["frames"]["cube"][0]["source"] == "estimate"
    assert first["frames"]["goal"][0]["source"] == "ground_truth"
    assert source.diagnostics[1]["frames"]["cube"][0]["source"] in ("estimate", "fallback")
    assert all(k in first for k in ("render_ms", "describe_ms", "fit_ms"))


def test_keypoint_frames_in_a_batch_are_those_of_lone_episodes(sources, pick_demos):
    """Two demo replays in one batch read the same keypoint frames as each alone: every
    episode is rendered in its own scene and keeps its own last good frame."""
    from msgbench.policy.replay import DemoReplayPolicy
    from msgbench.tasks.env import make_envs
    from msgbench.tasks.rollout import RolloutConfig, run_episodes

    spec, source = get_task("PickCube"), sources["PickCube"]
    demo = pick_demos.demos[1]
    seeds, kwargs = [demo.seed, 1005], dict(variation={"textured": True}, **CAMERA.env_kwargs())

    class Recorded:  # the frames the rollout got, per episode, in order
        def __init__(self):
            self.got = {}

        def reset(self, envs, spec):
            source.reset(envs, spec)

        def read(self, envs, names, rows):
            out = source.read(envs, names, rows)
            for j, row in enumerate(rows):
                self.got.setdefault(row, []).append(out["cube"][j].clone())
            return out

    together, lone = Recorded(), []
    envs = make_envs(spec, 2, **kwargs)
    try:
        run_episodes(spec, envs, DemoReplayPolicy(demo), seeds, RolloutConfig(stop_on_success=True),
                     frame_source=together)
        assert source.diagnostics[0]["rows"] == [0, 1]
    finally:
        envs.close()
    for seed in seeds:
        alone = Recorded()
        env = make_envs(spec, 1, **kwargs)
        try:
            run_episodes(spec, env, DemoReplayPolicy(demo), [seed], RolloutConfig(stop_on_success=True),
                         frame_source=alone)
        finally:
            env.close()
        lone.append(alone.got[0])
    for b in range(2):
        assert len(together.got[b]) == len(lone[b]) >= 2  # the start and the skill switch
        for a, c in zip(together.got[b], lone[b]):
            assert torch.equal(a, c)
    assert not torch.allclose(together.got[0][0], together.got[1][0])  # two scenes, two cube poses


def _image(spec, variation, seed=3):
    env = make_env(spec, variation=variation, **CAMERA.env_kwargs())
    try:
        env.reset(seed=seed)
        return capture(env, CAMERA.uid)[0].rgb.astype(np.float64)
    finally:
        env.close()


@pytest.fixture(scope="module")
def default_image():
    """The default StackCube scene, rendered once for the scene-option tests."""
    return _image(get_task("StackCube"), None)


@pytest.mark.parametrize("option", [{"textured": True}, {"instance": 1}, {"textured": True, "instance": 2},
                                    {"clutter": 4}, {"environment": 1}])
def test_each_scene_option_changes_the_rendered_scene(option, default_image):
    spec = get_task("StackCube")
    base, varied = default_image, _image(spec, option)
    changed = (np.abs(varied - base).max(-1) > 30).mean()
    assert changed > 0.002, (option, changed)  # > 0.2% of the pixels changed clearly
    if not option.get("environment"):  # only the objects change: most of the image stays
        assert changed < 0.5


def test_default_scene_is_unchanged_by_the_new_options(default_image):
    spec = get_task("StackCube")
    assert np.array_equal(default_image, _image(spec, {"textured": False, "instance": 0, "clutter": 0,
                                                            "environment": 0}))


def test_dino_frames_run_on_a_tiny_local_model(pick_demos, tmp_path, monkeypatch):
    """The dino path end to end in a rendered scene, on a tiny randomly initialised DINOv2
    written locally in facebook/dinov2-small's format and found through the environment
    variable: references, descriptors, matching, fit and the record (random features, so
    the estimate's quality is not checked)."""
    from msgbench.perception.dinov2 import Dinov2Config, random_dinov2

    folder = random_dinov2(Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                                        patch_size=8, image_size=64)).save_folder(tmp_path / "dinov2-tiny")
    monkeypatch.setenv("MSGBENCH_DINO_WEIGHTS", str(folder))
    spec = get_task("PickCube")
    source = KeypointFrameSource.from_demo(spec, pick_demos.demos[0], "dino", camera=CAMERA,
                                           backbone_options={"input_size": 64})
    assert source.backbone.name == "dino" and source.backbone.source == str(folder)
    env = make_env(spec, variation={"textured": True}, **CAMERA.env_kwargs())
    try:
        env.reset(seed=SCENE_SEEDS[0])
        source.reset(env, spec)
        est = source.read(env, ["cube", "goal"])
    finally:
        env.close()
    assert est["cube"].shape == (1, 7) and torch.isfinite(est["cube"]).all()
    record = source.diagnostics[-1]
    assert record["frames"]["cube"][0]["source"] in ("estimate", "low_confidence")
    assert record["frames"]["goal"][0]["source"] == "ground_truth"
    assert record["describe_ms"] > 0
