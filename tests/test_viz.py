"""Traces and viewers on a real PickCube episode: Rerun files read back, the viser viewer
scrubbed, a headless-browser screenshot, and the weight-schedule figure."""

import socket
import time
import urllib.request

import numpy as np
import pytest
import torch

from msgbench.viz.browser import find_chromium, screenshot
from msgbench.viz.schedules import demo_weights, plot_weight_schedules

SEED = 10_000
MAX_STEPS, SWITCH_AT = 48, 24  # the skill timeout moves the episode into its second skill
PARTICLES = 4
CAMERA_STEPS = 6
ARM = (0.9, 0.92, 0.93)  # the Panda's links: the base colour of their largest visual part


@pytest.fixture(scope="module")
def recorded(pick_demos, trained_streams, tmp_path_factory):
    """Real episodes of one trained stream set: flow + particle_2d and flow + logvar_2d
    recorded into one cell folder, an object-frame single-stream policy recorded apart, and
    a short episode with the default (non-recording) config. Streams: the session's MLP set
    (tests/streams.py), tiny MLPs, 200 steps on 3 demos."""
    from msgbench.compose.config import ComposeConfig
    from msgbench.compose.policy import MSGPolicy
    from msgbench.policy.baselines import msg_streams
    from msgbench.policy.single import SingleStreamPolicy
    from msgbench.tasks.env import make_env
    from msgbench.tasks.registry import get_task
    from msgbench.tasks.rollout import RolloutConfig, run_episode
    from msgbench.viz.record import record_episode
    from tests.streams import MLP

    spec = get_task("PickCube")
    trained = trained_streams(MLP)
    skills = trained.skills()
    starts = torch.stack([torch.as_tensor(d.ee_pose[0]) for d in pick_demos.demos])
    cell = tmp_path_factory.mktemp("cell")
    rollout = RolloutConfig(stop_on_success=True, max_steps=MAX_STEPS, skill_timeouts=[SWITCH_AT, MAX_STEPS],
                            record_objects=True, record_chunks=True, record_scene=True)
    env = make_env(spec)
    try:
        env.reset(seed=SEED)
        start_cube = spec.frame_readers["cube"](env)[0].clone()
        out = {}
        for weighting, k in (("particle_2d", PARTICLES), ("logvar_2d", 1)):
            policy = MSGPolicy(skills, ComposeConfig("flow", weighting=weighting, particles=k), start_poses=starts,
                               seed=0)
            ep = run_episode(spec, env, policy, SEED, rollout)
            path = record_episode(ep, spec, cell / weighting / f"ep_{SEED}.rrd",
                                  meta={"composer": "flow", "weighting": weighting})
            out[weighting] = (ep, path)
        msg = MSGPolicy(skills, ComposeConfig("flow", weighting="exponential"))
        plain = run_episode(spec, env, msg, SEED, RolloutConfig(stop_on_success=True, max_steps=8))
        single = run_episode(spec, env, SingleStreamPolicy([s[1] for s in skills]), SEED, rollout)  # object frame
        single_path = record_episode(single, spec, tmp_path_factory.mktemp("single") / "ep.rrd",
                                     stream_labels=[["cube"], ["goal"]])
    finally:
        env.close()
    # camera images: a short episode in a render-capable env (traces: {camera: true})
    from msgbench.tasks.scene_meshes import camera_env_kwargs

    env = make_env(spec, render=True, **camera_env_kwargs())
    try:
        camera = run_episode(spec, env, SingleStreamPolicy([s[1] for s in skills]), SEED,
                             RolloutConfig(stop_on_success=True, max_steps=CAMERA_STEPS, record_objects=True,
                                           record_chunks=True, record_scene=True, record_camera=True))
        camera_path = record_episode(camera, spec, tmp_path_factory.mktemp("camera") / "ep.rrd",
                                     stream_labels=[["cube"], ["goal"]])
    finally:
        env.close()
    checkpoints = [trained.path(c) for skill in msg_streams(spec) for c in skill]
    return {"spec": spec, "cell": cell, "episodes": out, "start_cube": start_cube, "plain": plain,
            "single": single_path, "checkpoints": checkpoints, "camera": (camera, camera_path)}


def _read_rrd(path):
    """Entity path -> {column: values}, over every non-static chunk, sorted by step."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1  # the default blueprint
    rows: dict[str, list[dict]] = {}
    for chunk in reader.stream().collect().stream().to_chunks():
        if chunk.is_static:
            continue
        cols = chunk.to_record_batch().to_pydict()
        n = chunk.num_rows
        rows.setdefault(chunk.entity_path, []).extend({k: v[i] for k, v in cols.items()} for i in range(n))
    out = {}
    for entity, rs in rows.items():
        rs.sort(key=lambda r: r["step"])
        out[entity] = {k: [r.get(k) for r in rs] for k in rs[0]}
    return out


@pytest.mark.slow
@pytest.mark.sim
def test_recording_reads_back_with_every_entity_timeline_and_normalised_weights(recorded):
    from msgbench.viz.trace import EpisodeTrace

    ep, path = recorded["episodes"]["particle_2d"]
    S, calls = ep.steps, np.asarray(ep.calls)
    assert S == MAX_STEPS and ep.skill[SWITCH_AT - 1] == 0 and ep.skill[SWITCH_AT] == 1
    # the opt-in object frames: (steps + 1, 7), starting where the reset put them
    assert set(ep.objects) == {"cube", "goal"} and ep.objects["cube"].shape == (S + 1, 7)
    assert torch.allclose(ep.objects["cube"][0], recorded["start_cube"].to(ep.objects["cube"].dtype))
    assert recorded["plain"].objects is None and recorded["plain"].chunks is None  # default unchanged

    data = _read_rrd(path)
    skill_calls = {"grasp": calls[calls < SWITCH_AT], "carry": calls[calls >= SWITCH_AT]}
    expected = {"/world/ee", "/world/objects/cube", "/world/objects/goal", "/world/trajectory",
                "/world/chunk/composed", "/progress/predicted", "/skill", "/gripper", "/success"}
    for skill, labels in (("grasp", ("EE", "cube")), ("carry", ("cube", "goal"))):
        for label in labels:
            expected |= {f"/world/chunk/streams/{skill}/{label}", f"/world/chunk/particles/{skill}/{label}"}
            expected |= {f"/weights/{g}/{skill}/{label}" for g in ("position", "rotation", "gripper")}
    assert expected <= set(data), sorted(expected - set(data))

    ee = data["/world/ee"]
    assert ee["step"] == list(range(S + 1)) and ee["chunk"][-1] == len(calls) - 1
    want = ep.trajectory[:, :3].numpy()
    assert np.allclose(np.array([t[0] for t in ee["Transform3D:translation"]]), want, atol=1e-6)
    w, x, y, z = ep.trajectory[5, 3:].tolist()
    assert np.allclose(ee["Transform3D:quaternion"][5][0], [x, y, z, w], atol=1e-6)  # Rerun's xyzw
    assert data["/world/objects/cube"]["step"] == list(range(S + 1))
    assert len(data["/world/trajectory"]["LineStrips3D:strips"][-1][0]) == S + 1  # the whole path at the end
    assert data["/world/chunk/composed"]["chunk"] == list(range(len(calls)))
    assert len(data["/world/chunk/particles/grasp/EE"]["Points3D:positions"][0]) == PARTICLES * 16
    assert data["/skill"]["Scalars:scalars"][SWITCH_AT] == [1.0] and data["/success"]["step"] == [S]

    trace = EpisodeTrace.load(path)
    for skill, at in skill_calls.items():
        labels = trace.labels(trace.skill_names.index(skill))
        for g in ("position", "rotation", "gripper"):
            per_stream = [data[f"/weights/{g}/{skill}/{label}"] for label in labels]
            assert [s["step"] for s in per_stream] == [list(at)] * 2
            total = np.sum([[v[0] for v in s["Scalars:scalars"]] for s in per_stream], axis=0)
            assert np.allclose(total, 1.0, atol=1e-6), total
    # the progress timeline: skill + composed progress at the weights' element, in thousandths
    prog = ep.chunks[1].progress[0, int(calls[2] - calls[1]) - 1].item()
    assert data["/weights/position/grasp/EE"]["progress"][1] == round(1000 * prog)
    first_carry = int(np.searchsorted(calls, SWITCH_AT))
    assert data["/weights/position/carry/cube"]["progress"][0] >= 1000
    assert np.allclose(trace.weights[first_carry], ep.diagnostics[first_carry].weights_chunk[0, :, 7].numpy())

    # a single-stream policy: one stream per skill, weight 1, its sample is the executed chunk
    single = _read_rrd(recorded["single"])
    assert "/world/chunk/particles/grasp/cube" not in single and "/weights/position/grasp/EE" not in single
    assert {v[0] for v in single["/weights/position/grasp/cube"]["Scalars:scalars"]} == {1.0}
    assert single["/weights/rotation/carry/goal"]["step"][0] == SWITCH_AT
    one = EpisodeTrace.load(recorded["single"])
    assert one.labels(0) == ["cube"] and set(one.n_streams) == {1}
    assert np.allclose(one.stream_samples[:, 0], one.composed)


@pytest.mark.slow
@pytest.mark.sim
def test_viewer_serves_the_episodes_and_the_slider_moves_the_scene(recorded):
    from msgbench.viz.trace import find_traces
    from msgbench.viz.viewer import _segments, serve

    viewer = serve(recorded["cell"])
    port = viewer.server.get_port()
    try:
        assert viewer.url == f"http://127.0.0.1:{port}" and len(viewer.episodes) == 2
        assert viewer.episodes == find_traces(recorded["cell"])
        with urllib.request.urlopen(viewer.url, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        viewer.select(viewer.episodes.index(find_traces(recorded["cell"] / "particle_2d")[0]))
        ep = recorded["episodes"]["particle_2d"][0]
        names = {"/world/ee", "/world/objects/cube", "/world/objects/goal", "/world/trajectory",
                 "/world/chunk/composed", "/world/chunk/streams/grasp/EE", "/world/chunk/streams/carry/goal",
                 "/world/chunk/particles/grasp/cube"}
        assert names <= set(viewer.nodes)
        assert np.allclose(viewer.nodes["/world/ee"].position, ep.trajectory[0, :3].numpy(), atol=1e-6)
        step = SWITCH_AT + 5
        viewer.slider.value = step  # what a client's slider does
        assert np.allclose(viewer.nodes["/world/ee"].position, ep.trajectory[step, :3].numpy(), atol=1e-6)
        assert np.allclose(viewer.nodes["/world/ee"].wxyz, ep.trajectory[step, 3:].numpy(), atol=1e-6)
        assert np.allclose(viewer.nodes["/world/objects/cube"].position, ep.objects["cube"][step, :3].numpy(),
                           atol=1e-6)
        c = viewer.trace.call_at(step)
        assert ep.calls[c] <= step < ep.calls[c] + 8
        composed = ep.chunks[c].poses[0, :, :3].numpy()
        assert np.allclose(viewer.nodes["/world/chunk/composed"].points, _segments(composed), atol=1e-5)
        assert viewer.nodes["/world/chunk/streams/carry/goal"].visible
        assert not viewer.nodes["/world/chunk/streams/grasp/EE"].visible  # the other skill's streams hide
        viewer.toggles["carry/goal"].value = False
        assert not viewer.nodes["/world/chunk/streams/carry/goal"].visible
        assert not viewer.nodes["/world/chunk/particles/carry/goal"].visible
        particle = find_traces(recorded["cell"] / "particle_2d")[0]
        viewer.picker.value = viewer.picker.options[1 - viewer.episodes.index(particle)]
        assert viewer.trace.meta["weighting"] == "logvar_2d" and viewer.slider.value == 0
        assert "/world/chunk/particles/grasp/cube" not in viewer.nodes  # K=1: no particles
        # the picker's labels: task, method, seed and outcome; the outcome filter
        outcomes = {w: "success" if e.success else "failure" for w, (e, _) in recorded["episodes"].items()}
        assert sorted(viewer.picker.options) == sorted(f"PickCube · msg:flow:{w} · seed {SEED} · {o}"
                                                       for w, o in outcomes.items())
        for outcome in ("success", "failure"):
            viewer.outcome.value = outcome  # what a client's dropdown does
            want = [w for w, o in outcomes.items() if o == outcome]
            if want:
                assert sorted(o.split(" · ")[1] for o in viewer.picker.options) == sorted(f"msg:flow:{w}" for w in want)
                assert viewer.trace.meta["weighting"] in want
            else:
                assert viewer.info.content.startswith(f"**no {outcome} episodes**")
        viewer.outcome.value = "all"
        assert len(viewer.picker.options) == 2
    finally:
        viewer.stop()
    with pytest.raises(ConnectionRefusedError):  # nothing listens there any more
        socket.create_connection(("127.0.0.1", port), timeout=5).close()
    with socket.socket() as s:  # and a new server can take the port (closed connections may linger in TIME_WAIT)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))


def test_episode_labels_are_unique_and_name_what_tells_them_apart():
    from msgbench.viz.viewer import episode_labels

    base = dict(task="PickCube", method="MSG flow", seed=10000, success=True)
    metas = [dict(base, demos=5), dict(base, demos=10), dict(base, demos=10, success=False),
             dict(base, composer="flow", method=None, weighting="constant", seed=3), dict(base, demos=5)]
    assert episode_labels(metas) == [
        "PickCube · MSG flow · seed 10000 · success · demos 5 #1",
        "PickCube · MSG flow · seed 10000 · success · demos 10",
        "PickCube · MSG flow · seed 10000 · failure",
        "PickCube · msg:flow:constant · seed 3 · success",
        "PickCube · MSG flow · seed 10000 · success · demos 5 #2",
    ]


def _rgb(path):
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB")).astype(int)


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.skipif(find_chromium() is None, reason="Debian's chromium is not installed (scripts/setup.sh installs it)")
def test_browser_renders_the_recorded_episode(recorded, tmp_path):
    import viser

    from msgbench.viz.style import STREAM_COLORS
    from msgbench.viz.viewer import serve

    viewer = serve(recorded["episodes"]["particle_2d"][1])  # one episode, by its .rrd
    try:
        viewer.slider.value = SWITCH_AT + 5  # in the carry skill: cube and goal streams
        shot = _rgb(screenshot(viewer.url, tmp_path / "viewer.png", ready_text="source weight per call"))
    finally:
        viewer.stop()
    empty = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        blank = _rgb(screenshot(f"http://127.0.0.1:{empty.get_port()}", tmp_path / "empty.png",
                                ready_text="Connected"))
    finally:
        empty.stop()
    assert shot.shape == blank.shape == (800, 1280, 3)
    changed = (np.abs(shot - blank).max(-1) > 40).mean()
    assert changed > 0.02, changed  # fraction of pixels that differ clearly (the page is mostly white)
    region = (slice(200, 740), slice(60, 900))  # the 3D canvas: below the browser's notice, left of the panel
    for colour in STREAM_COLORS[:2]:  # the two streams' samples and particles, in their own colours
        near = [int((np.abs(img[region] - np.array(colour)).max(-1) < 40).sum()) for img in (blank, shot)]
        assert near[0] == 0 and near[1] > 200, (colour, near)


@pytest.mark.slow
@pytest.mark.sim
def test_weight_schedule_figure_from_recorded_traces(recorded, tmp_path):
    from PIL import Image

    from msgbench.viz.schedules import demo_targets_from_checkpoints, trace_weights
    from msgbench.viz.trace import EpisodeTrace

    traces = {w: [path] for w, (_, path) in recorded["episodes"].items()}
    df = trace_weights(traces["logvar_2d"])
    trace = EpisodeTrace.load(traces["logvar_2d"][0])
    assert len(df) == 3 * int((trace.n_streams >= 2).sum())
    first = df[(df["call"] == 0) & (df["group"] == "rotation")]["weight"].item()
    assert first == pytest.approx(trace.group_weights()[0, 0, 1])
    targets = demo_targets_from_checkpoints(recorded["checkpoints"], ["grasp", "carry"])
    assert list(targets) == ["grasp", "carry"]
    # one row per aligned time step of the skill, the same steps for both of its streams
    assert all(len(t) == 2 and t[0].shape == t[1].shape and t[0].shape[0] > 10 and t[0].shape[1] == 6
               for t in targets.values())
    full = plot_weight_schedules(tmp_path / "full.png", traces=traces, demo_targets=targets, title="PickCube")
    bare = plot_weight_schedules(tmp_path / "bare.png", traces={})
    a = np.asarray(Image.open(full).convert("L")).astype(int)
    b = np.asarray(Image.open(bare).convert("L")).astype(int)
    assert a.shape == b.shape and a.shape[0] > 300 and a.shape[1] > 1000
    quarter = a.shape[1] // 4
    for panel in (1, 2, 3):  # (b), (c) and (d) hold data instead of "no traces"
        cols = slice(panel * quarter + 40, (panel + 1) * quarter - 10)
        assert (np.abs(a[60:, cols] - b[60:, cols]) > 60).mean() > 0.005, panel


def test_demo_variance_weights_match_the_precision_ratio():
    # position variances 0.01 and 0.04 m^2 -> source weight (1/0.01) / (1/0.01 + 1/0.04) = 0.8
    src = np.log(np.array([[0.01, 0.01, 0.01, 0.1, 0.1, 0.1]]))
    tgt = np.log(np.array([[0.04, 0.04, 0.04, 0.1, 0.1, 0.1]]))
    assert np.allclose(demo_weights([src, tgt]), [[0.8, 0.5]])
    grouped = np.log(np.array([[0.03, 0.2]])), np.log(np.array([[0.01, 0.2]]))
    assert np.allclose(demo_weights(grouped), [[0.25, 0.5]])


def test_schedule_figure_without_data_says_so(tmp_path):
    from PIL import Image

    out = plot_weight_schedules(tmp_path / "none.png", traces={"logvar_2d": []}, title="empty")
    img = np.asarray(Image.open(out).convert("L")).astype(int)
    h, quarter = img.shape[0], img.shape[1] // 4
    assert h > 300 and (img[60:, 40:quarter] < 128).mean() > 0.01  # panel (a): the five schedules
    for panel in (1, 2, 3):  # the rest: only a grey note in the middle, "no demo targets" / "no traces"
        centre = img[h // 2 - 20: h // 2 + 20, panel * quarter + 60: (panel + 1) * quarter - 60]
        inner = img[80: h - 80, panel * quarter + 60: (panel + 1) * quarter - 60]
        assert (centre < 160).sum() > 20 and (inner < 160).sum() == (centre < 160).sum(), panel


# ---------------------------------------------------------------- the scene
def _static(path):
    """Entity path -> {column: value} of every static chunk (one row each)."""
    from rerun.chunk import RrdReader

    out: dict[str, dict] = {}
    for chunk in RrdReader(path).stream().collect().stream().to_chunks():
        if chunk.is_static:
            cols = chunk.to_record_batch().to_pydict()
            out.setdefault(chunk.entity_path, {}).update({k: v[-1] for k, v in cols.items()})
    return out


LINKS = [f"panda/panda_link{i}" for i in range(8)] + ["panda/panda_hand", "panda/panda_leftfinger",
                                                      "panda/panda_rightfinger"]


@pytest.mark.slow
@pytest.mark.sim
def test_scene_meshes_are_the_simulators_own_geometry():
    from msgbench.tasks.env import make_env
    from msgbench.tasks.registry import get_task
    from msgbench.tasks.scene_meshes import scene_meshes, scene_poses

    spec = get_task("PickCube")
    env = make_env(spec)  # no render backend: colours come from a render-capable twin
    rendered = make_env(spec, render=True)
    try:
        env.reset(seed=SEED)
        rendered.reset(seed=SEED)
        meshes, poses = scene_meshes(env), scene_poses(env)
        u = env.unwrapped
        assert set(meshes) == set(LINKS) | {"table-workspace", "ground", "cube", "goal_site"}
        assert "panda/panda_hand_tcp" in poses and "panda/panda_hand_tcp" not in meshes  # no geometry
        for name, m in meshes.items():
            assert m["vertices"].dtype == np.float32 and m["faces"].dtype == np.int32 and m["color"].shape == (4,)
            assert m["faces"].min() >= 0 and m["faces"].max() < len(m["vertices"]), name
        assert sum(len(m["vertices"]) for m in meshes.values()) < 2000  # compact: convex hulls and primitives
        half = float(u.cube_half_size)  # the cube's collision box, in its own frame
        assert np.allclose(np.abs(meshes["cube"]["vertices"]), half, atol=1e-6) and len(meshes["cube"]["vertices"]) == 8
        radius = np.linalg.norm(meshes["goal_site"]["vertices"], axis=1)  # visual only: the goal marker's sphere
        assert np.allclose(radius, float(u.goal_thresh), rtol=1e-3)
        assert np.allclose(meshes["cube"]["color"], [1, 0, 0, 1])
        assert np.allclose(meshes["goal_site"]["color"], [0, 1, 0, 1])
        for link in LINKS:
            assert np.allclose(meshes[link]["color"][:3], ARM, atol=0.01), link
        # a render-capable env gives the same meshes and colours from its own materials
        again = scene_meshes(rendered)
        assert set(again) == set(meshes)
        for name in meshes:
            assert np.array_equal(again[name]["vertices"], meshes[name]["vertices"]), name
            assert np.allclose(again[name]["color"], meshes[name]["color"], atol=1e-3), name
        assert np.allclose(poses["cube"], spec.frame_readers["cube"](env)[0].numpy(), atol=1e-6)
        assert np.allclose(poses["panda/panda_hand"], u.agent.robot.links_map["panda_hand"].pose.raw_pose[0].numpy())
        assert all(p.shape == (7,) and p.dtype == np.float64 for p in poses.values())
    finally:
        env.close()
        rendered.close()


@pytest.mark.slow
@pytest.mark.sim
def test_recordings_hold_the_scene_as_meshes_that_move(recorded):
    ep, path = recorded["episodes"]["particle_2d"]
    S = ep.steps
    assert set(ep.scene_meshes) >= set(LINKS) | {"cube", "table-workspace"}
    assert all(p.shape == (S + 1, 7) and p.dtype == torch.float64 for p in ep.scene_poses.values())
    assert torch.allclose(ep.scene_poses["cube"], ep.objects["cube"], atol=1e-6)
    static, data = _static(path), _read_rrd(path)
    for body, mesh in ep.scene_meshes.items():
        entity = f"/world/scene/{body}"
        assert np.allclose(np.array(static[entity]["Mesh3D:vertex_positions"]), mesh["vertices"], atol=1e-6)
        assert len(static[entity]["Mesh3D:triangle_indices"]) == len(mesh["faces"])
        assert static[entity]["Mesh3D:albedo_factor"][0] >> 24 == round(255 * float(mesh["color"][0]))  # 0xRRGGBBAA
        poses = ep.scene_poses[body].numpy()
        if np.ptp(poses, axis=0).max() < 1e-7:  # never moves: one static pose
            assert np.allclose(static[entity]["Transform3D:translation"][0], poses[0, :3], atol=1e-6), body
        else:
            assert data[entity]["step"] == list(range(S + 1)), body
            got = np.array([t[0] for t in data[entity]["Transform3D:translation"]])
            assert np.allclose(got, poses[:, :3], atol=1e-6), body
    assert "/world/scene/panda/panda_link5" in data and "/world/scene/ground" not in data  # the arm moves

    # the viewer shows the same bodies as meshes that follow the slider
    from msgbench.viz.viewer import serve

    viewer = serve(path)
    try:
        assert {f"/world/scene/{b}" for b in ep.scene_meshes} <= set(viewer.nodes)
        viewer.slider.value = SWITCH_AT
        for body in ("cube", "panda/panda_hand", "panda/panda_link4"):
            node, pose = viewer.nodes[f"/world/scene/{body}"], ep.scene_poses[body][SWITCH_AT].numpy()
            assert np.allclose(node.position, pose[:3], atol=1e-6) and np.allclose(node.wxyz, pose[3:], atol=1e-6)
    finally:
        viewer.stop()


@pytest.mark.slow
@pytest.mark.sim
def test_camera_images_are_traced_recorded_and_shown(recorded):
    from msgbench.tasks.scene_meshes import CAMERA_SIZE
    from msgbench.viz.trace import EpisodeTrace
    from msgbench.viz.viewer import serve

    ep, path = recorded["camera"]
    assert len(ep.camera) == ep.steps + 1 == CAMERA_STEPS + 1
    trace = EpisodeTrace.load(path)
    assert trace.camera.shape == (ep.steps + 1, CAMERA_SIZE, CAMERA_SIZE, 3) and trace.camera.dtype == np.uint8
    jpeg_error = np.abs(trace.camera[-1].astype(int) - ep.camera[-1]).mean()
    assert jpeg_error < 8 and trace.camera[0].std() > 10  # stored as JPEG (quality 85); a scene, not a blank
    red = (trace.camera[0, ..., 0] > 150) & (trace.camera[0, ..., 1:].max(-1) < 80)
    assert red.sum() > 5  # the red cube is in view
    data = _read_rrd(path)
    assert data["/camera"]["step"] == list(range(ep.steps + 1))
    assert all(m == ["image/jpeg"] for m in data["/camera"]["EncodedImage:media_type"])
    viewer = serve(path)
    try:
        assert viewer.camera_image is not None
        viewer.slider.value = ep.steps
        assert np.array_equal(viewer.camera_image.image, trace.camera[ep.steps])
    finally:
        viewer.stop()


def _project(camera, points):
    """World points (N, 3) -> pixels (N, 2) of a viser client's camera (OpenCV axes: +z
    forward, +y down; fov vertical, radians)."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = camera.wxyz
    rot = Rotation.from_quat([x, y, z, w]).as_matrix()
    local = (np.asarray(points) - np.asarray(camera.position)) @ rot  # R^T (p - t), row vectors
    f = camera.image_height / 2 / np.tan(camera.fov / 2)
    return np.stack([f * local[:, 0] / local[:, 2] + camera.image_width / 2,
                     f * local[:, 1] / local[:, 2] + camera.image_height / 2], -1)


def _client_camera(viewer, width: int, height: int, timeout: float = 10.0):
    """The browser's camera as viser last heard of it, once it reports the page's size: on
    a loaded machine its first report can predate the viewport's size override (it was
    1280 x 657 once, with the screenshot at 1280 x 800)."""
    deadline = time.monotonic() + timeout
    while True:
        camera = next(iter(viewer.server.get_clients().values())).camera
        if (camera.image_width, camera.image_height) == (width, height) or time.monotonic() > deadline:
            return camera
        time.sleep(0.2)


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.skipif(find_chromium() is None, reason="Debian's chromium is not installed (scripts/setup.sh installs it)")
def test_browser_shows_the_robot_and_the_cube_in_their_colours(recorded, tmp_path):
    from msgbench.viz.browser import BrowserSession
    from msgbench.viz.viewer import serve

    ep, path = recorded["episodes"]["particle_2d"]
    viewer = serve(path)
    try:
        viewer.slider.value = 0  # the cube on the table, the arm above it
        with BrowserSession(viewer.url, ready_text="source weight per call") as page:
            shot = _rgb(page.capture(tmp_path / "scene.png"))
            camera = _client_camera(viewer, shot.shape[1], shot.shape[0])
            hidden = [n for b in ("cube", *LINKS) for n in [viewer.nodes[f"/world/scene/{b}"]]]
            for node in hidden:
                node.visible = False
            bare = _rgb(page.capture(tmp_path / "no_robot.png"))
    finally:
        viewer.stop()
    assert (camera.image_width, camera.image_height) == (1280, 800) == (shot.shape[1], shot.shape[0])
    redness = lambda img: img[..., 0] - img[..., 1:].max(-1)  # noqa: E731

    def around(img, uv, r):
        u, v = np.round(uv).astype(int)
        return img[max(v - r, 0): v + r + 1, max(u - r, 0): u + r + 1].reshape(-1, 3)

    cube_uv = _project(camera, ep.scene_poses["cube"][0, :3].numpy()[None])[0]
    assert 0 < cube_uv[0] < 940 and 0 < cube_uv[1] < 800  # left of the control panel
    red = [int((redness(around(img, cube_uv, 8)) > 100).sum()) for img in (shot, bare)]
    assert red[0] - red[1] >= 60, red  # red where the cube is, and because of the cube (its frame's x axis is red too)
    arm = 0
    for link in ("panda/panda_link3", "panda/panda_link4", "panda/panda_link5", "panda/panda_hand"):
        uv = _project(camera, ep.scene_poses[link][0, :3].numpy()[None])[0]
        seen, behind = around(shot, uv, 3), around(bare, uv, 3)
        grey = (seen.min(-1) > 120) & (seen.max(-1) - seen.min(-1) < 40)  # the links' light grey, shaded
        changed = np.abs(seen - behind).max(-1) > 30
        arm += int((grey & changed).sum() >= 25)
    assert arm >= 3, arm  # the arm's links are drawn where the simulator put them
    table = (np.abs(bare[200:740, 60:900] - np.array([212, 125, 77])).max(-1) < 60).mean()
    assert table > 0.1, table  # the table's wood colour fills much of the view
