"""Demo storage: ManiSkill's format, replay, cache keys and corruption detection."""

import json
import shutil

import h5py
import numpy as np
import pytest
import torch

import msgbench.geometry as g
from msgbench.data.dataset import stream_samples
from msgbench.data.demos import DemoFileError, load_demo_set
from msgbench.data.skills import segment_by_gripper, spans
from msgbench.policy.api import HORIZON
from msgbench.policy.replay import DemoReplayPolicy
from msgbench.tasks.env import make_env
from msgbench.tasks.recording import get_demos
from msgbench.tasks.registry import get_task
from msgbench.tasks.rollout import RolloutConfig, run_episode

pytestmark = [pytest.mark.slow, pytest.mark.sim]


def test_files_are_maniskill_trajectories(pick_demos):
    meta = json.loads((pick_demos.path / "trajectories.json").read_text())
    assert meta["env_info"]["env_id"] == "PickCube-v1"
    assert [e["episode_seed"] for e in meta["episodes"]] == [0, 1, 2]
    assert all(e["success"] for e in meta["episodes"])
    with h5py.File(pick_demos.path / "trajectories.h5") as f:
        for i, d in enumerate(pick_demos.demos):
            assert f[f"traj_{i}/actions"].shape == (d.n_steps, 7)
            assert "env_states" in f[f"traj_{i}"]
    d = pick_demos.demos[0]
    assert d.ee_pose.shape == (d.n_steps + 1, 7) and d.target_pose.shape == (d.n_steps, 7)
    assert set(d.objects) == {"cube", "goal_site"} and set(d.frames) == {"cube", "goal"}


@pytest.fixture(scope="module")
def env():
    """One PickCube env for the module's episodes (each reset from its seed)."""
    env = make_env(get_task("PickCube"))
    yield env
    env.close()


def test_replaying_actions_from_the_seed_reproduces_success(pick_demos, env):
    for d in pick_demos.demos:
        env.reset(seed=d.seed)
        success = False
        for a in d.actions:
            *_, info = env.step(torch.as_tensor(a)[None])
            success = bool(info["success"].item())
        assert success


def test_same_key_reuses_identical_demos(pick_demos, demo_cache):
    again = get_demos(get_task("PickCube"), 3, 0, root=demo_cache)
    assert again.path == pick_demos.path
    for a, b in zip(again.demos, pick_demos.demos):
        assert np.array_equal(a.actions, b.actions)


def test_recording_is_deterministic(pick_demos, tmp_path):
    fresh = get_demos(get_task("PickCube"), 1, 0, root=tmp_path)
    assert np.array_equal(fresh.demos[0].actions, pick_demos.demos[0].actions)


@pytest.mark.parametrize("damage", ["truncate", "h5_4kb", "json_bytes", "manifest_value", "no_sums",
                                    "no_manifest", "bad_json"])
def test_corrupt_demo_set_gives_a_clear_error(pick_demos, tmp_path, damage):
    copy = tmp_path / "set"
    shutil.copytree(pick_demos.path, copy)
    h5, js, manifest = copy / "trajectories.h5", copy / "trajectories.json", copy / "manifest.json"
    if damage == "truncate":
        h5.write_bytes(h5.read_bytes()[: h5.stat().st_size // 2])
        match = "trajectories.h5: damaged"
    elif damage == "h5_4kb":  # 4 kB overwritten in the middle: the file still opens
        blob = h5.read_bytes()
        mid = len(blob) // 2
        h5.write_bytes(blob[:mid] + bytes(4096) + blob[mid + 4096:])
        match = "trajectories.h5: damaged"
    elif damage == "json_bytes":
        js.write_text(js.read_text().replace('"success": true', '"success": fals', 1))
        match = "trajectories.json: damaged"
    elif damage == "manifest_value":  # still valid JSON, with another number in it
        text = manifest.read_text()
        manifest.write_text(text.replace('"success_rate": 1.0', '"success_rate": 0.5'))
        assert manifest.read_text() != text
        match = "manifest.json: damaged"
    elif damage == "no_sums":
        (copy / "SHA256SUMS").unlink()
        match = "SHA256SUMS: missing"
    elif damage == "no_manifest":
        manifest.unlink()
        match = "manifest.json: missing"
    else:
        manifest.write_text("{not json")
        match = "manifest.json: damaged"
    with pytest.raises(DemoFileError, match=match) as e:
        load_demo_set(copy)
    assert "delete" in str(e.value).lower() and "rerun" in str(e.value)


def test_node_copy_of_demos_is_replaced_unless_it_is_the_one_sent(pick_demos, tmp_path, monkeypatch):
    """A worker's node-local copy is used only while it matches the bytes sent to it."""
    from msgbench.checksum import read_folder
    from msgbench.run.stages import local_demos
    from msgbench.suite.plan import DemoJob
    from msgbench.suite.schema import TaskEntry

    monkeypatch.setenv("MSGBENCH_NODE_CACHE", str(tmp_path / "node"))
    job = DemoJob(TaskEntry(name="PickCube"), 3, 0)
    assert job.key == pick_demos.key
    files = read_folder(pick_demos.path)
    node = job.path(tmp_path / "node")
    assert local_demos(job, files).path == node
    h5 = node / "trajectories.h5"
    h5.write_bytes(h5.read_bytes()[:-4096] + bytes(4096))  # damaged in place, manifest untouched
    ds = local_demos(job, files)
    assert h5.read_bytes() == files["trajectories.h5"] and len(ds) == 3
    before = h5.stat().st_mtime_ns
    local_demos(job, files)  # the right copy: reused
    assert h5.stat().st_mtime_ns == before


def test_expert_skill_labels_and_gripper_fallback_agree_on_a_known_demo(pick_demos):
    # PickCube's expert ends skill 0 after the close command has settled for 8 steps;
    # the gripper fallback starts skill 1 at the close command itself.
    for d in pick_demos.demos:
        (s0, e0), (s1, e1) = spans(d.skill)
        assert s0 == 0 and e1 == d.n_steps and e0 == s1
        assert np.all(d.gripper[:e0 - 8] == 1.0) and np.all(d.gripper[e0 - 8:] == -1.0)
        fallback = segment_by_gripper(d.gripper)
        assert spans(fallback)[0] == (0, e0 - 8)


def test_gripper_skill_source_relabels_demos(pick_demos, demo_cache):
    relabelled = get_demos(get_task("PickCube"), 3, 0, root=demo_cache, skills="gripper")
    for d, orig in zip(relabelled.demos, pick_demos.demos):
        assert spans(d.skill)[0][1] == spans(orig.skill)[0][1] - 8
    with pytest.raises(ValueError, match="unknown skill source"):
        get_demos(get_task("PickCube"), 3, 0, root=demo_cache, skills="phase")


def test_local_dataset_inverts_to_world(pick_demos):
    samples = stream_samples(pick_demos.demos, skill=1, frame="cube", horizon=HORIZON)
    d0 = pick_demos.demos[0]
    start = spans(d0.skill)[1][0]
    assert torch.allclose(samples.frame[0], torch.as_tensor(d0.frames["cube"][start]))
    world = g.to_world(samples.chunk, samples.frame[:, None])
    first = world[samples.demo == 0][0]
    assert torch.allclose(first[:, :3], torch.as_tensor(d0.target_pose[start:start + 16, :3]), atol=1e-9)
    assert samples.progress.max() == 1.0 and samples.progress.min() > 0
    every = stream_samples(pick_demos.demos, skill=1, frame="cube", horizon=HORIZON, rule="every_chunk")
    assert not torch.allclose(every.frame, samples.frame)  # the grasped cube moves


def test_rollout_with_replay_policy_succeeds(pick_demos, env):
    spec = get_task("PickCube")
    for d in pick_demos.demos:
        ep = run_episode(spec, env, DemoReplayPolicy(d), d.seed, RolloutConfig(stop_on_success=True))
        assert ep.success, f"seed {d.seed}"
        assert ep.trajectory.shape == (ep.steps + 1, 7)
        assert ep.skill.max() == 1 and ep.skill_timeouts == []
        assert ep.calls[0] == 0 and ep.calls[1] == 8


def test_skill_timeout_fires_and_is_recorded(pick_demos, env):
    spec = get_task("PickCube")
    d = pick_demos.demos[0]
    ep = run_episode(spec, env, DemoReplayPolicy(d), d.seed,
                     RolloutConfig(stop_on_success=True, skill_timeouts=[8, 100], switch_threshold=2.0, max_steps=40))
    assert ep.skill_timeouts[0] == 0
    assert int(ep.skill[8]) == 1  # moved on after 8 steps


def test_train_refuses_a_damaged_cached_checkpoint(pick_demos, demo_cache, monkeypatch):
    """`msgbench train` reuses a cached stream only if its bytes match their SHA-256."""
    from typer.testing import CliRunner

    from msgbench.cli import app

    monkeypatch.setenv("MSGBENCH_CACHE", str(demo_cache))
    args = ["train", "PickCube", "-n", "3", "--seed", "0", "--streams", "object_frame", "--steps", "2"]
    first = CliRunner().invoke(app, args)
    assert first.exit_code == 0, first.output
    path = next(line for line in first.output.splitlines() if line.endswith(".safetensors"))
    blob = open(path, "rb").read()
    with open(path, "r+b") as f:  # 4 kB of weights overwritten in place
        f.seek(len(blob) - 8192)
        f.write(bytes(4096))
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 2 and "Traceback" not in again.output
    assert f"{path}: damaged" in again.output and "delete" in again.output
    with open(path, "wb") as f:  # restored for the other tests of this session
        f.write(blob)
