"""A viser app over recorded episodes: the scene, a time slider, an episode picker,
per-stream toggles and a weights plot. It reads episode traces (``.npz``), never models.

    serve(path, host="127.0.0.1", port=None) -> Viewer   # .url, .stop()

``path`` is one episode (its ``.npz`` or ``.rrd``), a cell folder, or a suite's results
folder (searched recursively). ``msgbench view PATH`` serves it until Ctrl-C. The picker
names each episode by task, method, evaluation seed and outcome (``PickCube · msg:flow:
exponential · seed 10000 · success``), and an outcome filter lists only the successes or
the failures.

Scene nodes (``<skill>/<label>`` names a stream, as in the recordings):
``/world/scene/<body>`` (when the episode recorded its scene: each robot link, the table,
the ground and the task's objects as meshes in their own colours, e.g.
``/world/scene/panda/panda_link3``, ``/world/scene/cube``), ``/world/ee``,
``/world/objects/<name>`` (frames), ``/world/trajectory`` (the executed path),
``/world/chunk/composed`` (the current call's chunk),
``/world/chunk/streams/<skill>/<label>`` (each stream's own sample) and
``/world/chunk/particles/<skill>/<label>`` (its particles). Moving the slider to step i
puts the frames and the scene's bodies at their step-i poses and shows the chunk of the
call executed at i. A traced camera image shows in the panel.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from msgbench.viz.style import COMPOSED_COLOR, TRAJECTORY_COLOR, stream_color
from msgbench.viz.trace import EpisodeTrace, find_traces, read_meta


def _segments(points: np.ndarray) -> np.ndarray:
    """(N, 3) polyline -> (N-1, 2, 3) segments, float32."""
    p = np.asarray(points, dtype=np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


OUTCOMES = ("all", "success", "failure")


def _method(meta: dict) -> str:
    if meta.get("method"):
        return str(meta["method"])
    parts = [str(meta[k]) for k in ("composer", "weighting") if meta.get(k)]
    return ":".join(["msg", *parts]) if parts else "?"


def episode_label(meta: dict) -> str:
    """``task · method · seed S · success|failure`` from a trace's meta."""
    outcome = "success" if meta.get("success") else "failure"
    return f"{meta.get('task', '?')} · {_method(meta)} · seed {meta.get('seed', '?')} · {outcome}"


def episode_labels(metas: list[dict]) -> list[str]:
    """One label per episode, unique: where two read the same, the options that tell them
    apart (demos, training seed, scene) are added, and a number as the last resort."""
    labels = [episode_label(m) for m in metas]
    for key, name in (("demos", "demos"), ("train_seed", "train seed"), ("variation", "scene")):
        for label in {x for x in labels if labels.count(x) > 1}:
            group = [i for i, x in enumerate(labels) if x == label]
            if len({str(metas[i].get(key)) for i in group}) > 1:
                for i in group:
                    labels[i] = f"{label} · {name} {metas[i].get(key, '?')}"
    twice = {x for x in labels if labels.count(x) > 1}
    seen: dict[str, int] = {}
    for i, label in enumerate(labels):
        if label in twice:
            seen[label] = seen.get(label, 0) + 1
            labels[i] = f"{label} #{seen[label]}"
    return labels


class Viewer:
    """The running app. Attributes: server (viser.ViserServer), url, episodes (trace
    paths), trace (the current EpisodeTrace), nodes (scene node name -> handle),
    slider, picker, toggles (stream ``<skill>/<label>`` -> checkbox)."""

    def __init__(self, path: Path, host: str = "127.0.0.1", port: int | None = None):
        import viser

        root = Path(path)
        self.episodes = find_traces(root)
        if not self.episodes:
            raise FileNotFoundError(f"{root}: no episode traces (*.npz written by record_episode) in it")
        self._root = root if root.is_dir() else root.parent
        self._lock = threading.RLock()
        self.server = viser.ViserServer(host=host, port=0 if port is None else port, verbose=False)
        self.url = f"http://{host}:{self.server.get_port()}"
        try:
            self._build_app()
        except BaseException:
            self.server.stop()
            raise

    def _build_app(self) -> None:
        self.nodes: dict = {}
        self.toggles: dict = {}
        self._gui_episode: list = []
        self.metas = [read_meta(p) for p in self.episodes]
        self._labels = episode_labels(self.metas)
        gui = self.server.gui
        n_ok = sum(bool(m.get("success")) for m in self.metas)
        self.outcome = gui.add_dropdown(f"outcome ({n_ok} of {len(self.metas)} succeeded)", OUTCOMES,
                                        initial_value="all")
        self.picker = gui.add_dropdown("episode", self._labels, initial_value=self._labels[0])
        self.outcome.on_update(lambda _: self.filter(self.outcome.value))
        self.slider = gui.add_slider("step", min=0, max=1, step=1, initial_value=0)
        self.show_particles = gui.add_checkbox("particles", True)
        self.show_composed = gui.add_checkbox("composed chunk", True)
        self.info = gui.add_markdown("")
        self._streams_folder = gui.add_folder("streams")
        self.picker.on_update(lambda _: self.select(self._labels.index(self.picker.value)))
        self.slider.on_update(lambda _: self.set_step(int(self.slider.value)))
        for box in (self.show_particles, self.show_composed):
            box.on_update(lambda _: self.set_step(int(self.slider.value)))
        # no environment map (its image would be fetched from the network); plain lights
        self.server.scene.configure_environment_map(None)
        self.server.scene.configure_default_lights(True, cast_shadow=False)
        self.server.scene.add_light_hemisphere("/lights/sky", sky_color=(255, 255, 255), ground_color=(120, 110, 100),
                                               intensity=1.2, wxyz=(0.7071068, 0.7071068, 0.0, 0.0))  # sky along +z
        self._grid = None
        self.camera_image = None
        self.select(0)

    # ---------------------------------------------------------------- episode
    def shown(self, outcome: str | None = None) -> list[int]:
        """Indices of the episodes the picker lists under ``outcome`` (default: the filter's)."""
        outcome = self.outcome.value if outcome is None else outcome
        if outcome == "all":
            return list(range(len(self.episodes)))
        want = outcome == "success"
        return [i for i, m in enumerate(self.metas) if bool(m.get("success")) == want]

    def filter(self, outcome: str) -> None:
        """List only the episodes of ``outcome`` (all, success, failure) in the picker; the
        shown episode moves to the first of them if it is not one. With none, the picker
        keeps its list and the info panel says so."""
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {', '.join(OUTCOMES)}, got {outcome!r}")
        with self._lock:
            if self.outcome.value != outcome:
                self.outcome.value = outcome  # calls filter again through the dropdown's callback
                return
            keep = self.shown(outcome)
            if not keep:
                self.info.content = f"**no {outcome} episodes** among the {len(self.episodes)} here"
                return
            self.picker.options = tuple(self._labels[i] for i in keep)
            current = self._labels.index(self.picker.value) if self.picker.value in self._labels else -1
            if current not in keep:
                self.select(keep[0])

    def select(self, index: int) -> None:
        """Show episode ``index`` of :attr:`episodes`, at step 0."""
        with self._lock:
            if self._labels[index] not in self.picker.options:  # the outcome filter hides it
                self.outcome.value = "all"
            self.trace = trace = EpisodeTrace.load(self.episodes[index])
            for name, node in self.nodes.items():
                if name.rsplit("/", 1)[0] not in self.nodes:  # removing a node removes its children
                    node.remove()
            for handle in self._gui_episode:
                handle.remove()
            self.nodes, self.toggles, self._gui_episode = {}, {}, []
            self._build_scene(trace)
            self._build_gui(trace)
            if self.picker.value != self._labels[index]:
                self.picker.value = self._labels[index]
            self.slider.max = trace.steps
            if self.slider.value != 0:
                self.slider.value = 0  # calls set_step through the slider's callback
            else:
                self.set_step(0)

    def _build_scene(self, trace: EpisodeTrace) -> None:
        scene = self.server.scene
        if not trace.scene_meshes and self._grid is None:  # a grid stands in for a scene not recorded
            self._grid = scene.add_grid("/grid", width=2.0, height=2.0, cell_size=0.1, section_size=0.5)
        elif trace.scene_meshes and self._grid is not None:
            self._grid.remove()
            self._grid = None
        for body, mesh in (trace.scene_meshes or {}).items():
            name = f"/world/scene/{body}"
            rgba = np.clip(np.asarray(mesh["color"], dtype=np.float64), 0.0, 1.0)
            pose = trace.scene_poses[body][0]
            self.nodes[name] = scene.add_mesh_simple(
                name, np.asarray(mesh["vertices"], np.float32), np.asarray(mesh["faces"], np.uint32),
                color=tuple(int(round(255 * c)) for c in rgba[:3]), opacity=None if rgba[3] >= 1 else float(rgba[3]),
                flat_shading=True, side="double", position=pose[:3], wxyz=pose[3:7])
        self.nodes["/world/ee"] = scene.add_frame("/world/ee", axes_length=0.06, axes_radius=0.004)
        for name in trace.objects:
            self.nodes[f"/world/objects/{name}"] = scene.add_frame(f"/world/objects/{name}", axes_length=0.05,
                                                                   axes_radius=0.003)
        for node in [n for n in self.nodes if not n.startswith("/world/scene/")]:  # a tag that moves with each frame
            self.nodes[f"{node}/label"] = scene.add_label(f"{node}/label", node.rsplit("/", 1)[-1],
                                                          font_screen_scale=0.8)
        self.nodes["/world/trajectory"] = scene.add_line_segments(
            "/world/trajectory", _segments(trace.trajectory[:, :3]), TRAJECTORY_COLOR, thickness=2.0,
            thickness_units="screen")
        T = trace.composed.shape[1]
        still = np.repeat(trace.trajectory[:1, :3], max(T, 2), 0)
        self.nodes["/world/chunk/composed"] = scene.add_line_segments(
            "/world/chunk/composed", _segments(still), COMPOSED_COLOR, thickness=4.0, thickness_units="screen")
        for k, skill in enumerate(trace.skill_names):
            for f, label in enumerate(trace.labels(k)):
                name = f"/world/chunk/streams/{skill}/{label}"
                self.nodes[name] = scene.add_line_segments(name, _segments(still), stream_color(f), thickness=3.0,
                                                           thickness_units="screen", visible=False)
                if trace.particles is not None:
                    name = f"/world/chunk/particles/{skill}/{label}"
                    pts = np.repeat(trace.trajectory[:1, :3], trace.particles.shape[2] * T, 0)
                    self.nodes[name] = scene.add_point_cloud(name, pts.astype(np.float32), stream_color(f),
                                                             point_size=0.006, point_shape="circle", visible=False)
        seen = np.concatenate([trace.trajectory[:, :3], *[p[:, :3] for p in trace.objects.values()]])
        lo, hi = seen.min(0), seen.max(0)
        # with the robot drawn, step back far enough to see the arm around the workspace
        centre, size = (lo + hi) / 2, max(float(np.max(hi - lo)), 0.45 if trace.scene_meshes else 0.2)
        self.server.initial_camera.look_at = tuple(centre)
        self.server.initial_camera.position = tuple(centre + size * np.array([1.2, -1.2, 0.9]))

    def _build_gui(self, trace: EpisodeTrace) -> None:
        from viser import uplot

        gui = self.server.gui
        self.camera_image = None
        if trace.camera is not None:
            self.camera_image = gui.add_image(trace.camera[0], label="camera", format="jpeg")
            self._gui_episode.append(self.camera_image)
        with self._streams_folder:
            for k, skill in enumerate(trace.skill_names):
                for f, label in enumerate(trace.labels(k)):
                    key = f"{skill}/{label}"
                    box = gui.add_checkbox(key, True)
                    box.on_update(lambda _: self.set_step(int(self.slider.value)))
                    self.toggles[key] = box
                    self._gui_episode.append(box)
        if len(trace.calls):
            w = trace.group_weights()[:, 0]  # the source stream's weight; targets share 1 - w
            x = trace.calls.astype(np.float64)
            prog = np.nan_to_num(trace.weight_progress(), nan=0.0)
            series = (uplot.Series(label="step"),
                      uplot.Series(label="source pos", stroke="#e67814", width=2),
                      uplot.Series(label="source rot", stroke="#1e6edc", width=2),
                      uplot.Series(label="source grip", stroke="#28aa3c", width=1),
                      uplot.Series(label="progress", stroke="#444444", width=1, dash=[4, 4]))
            plot = gui.add_uplot((x, w[:, 0], w[:, 1], w[:, 2], prog), series, title="source weight per call",
                                 scales={"x": uplot.Scale(time=False), "y": uplot.Scale(range=(0.0, 1.0))},
                                 aspect=1.6)
            self._gui_episode.append(plot)

    # ------------------------------------------------------------------ time
    def set_step(self, step: int) -> None:
        """Move the scene to ``step`` (0..S): frame poses, and the chunk executed there."""
        with self._lock:
            trace = self.trace
            i = int(np.clip(step, 0, trace.steps))
            ee = trace.trajectory[i]
            self.nodes["/world/ee"].position, self.nodes["/world/ee"].wxyz = ee[:3], ee[3:7]
            for name, poses in trace.objects.items():
                node = self.nodes[f"/world/objects/{name}"]
                node.position, node.wxyz = poses[i, :3], poses[i, 3:7]
            for body, poses in (trace.scene_poses or {}).items():
                node = self.nodes[f"/world/scene/{body}"]
                node.position, node.wxyz = poses[i, :3], poses[i, 3:7]
            if self.camera_image is not None:
                self.camera_image.image = trace.camera[i]
            if not len(trace.calls):
                return
            c = trace.call_at(i)
            k = int(trace.call_skill[c])
            composed = self.nodes["/world/chunk/composed"]
            ok = bool(np.isfinite(trace.composed[c]).all())
            if ok:
                composed.points = _segments(trace.composed[c, :, :3])
            composed.visible = ok and self.show_composed.value
            for kk, skill in enumerate(trace.skill_names):
                for f, label in enumerate(trace.labels(kk)):
                    on = kk == k and f < trace.n_streams[c] and self.toggles[f"{skill}/{label}"].value
                    line = self.nodes[f"/world/chunk/streams/{skill}/{label}"]
                    if on and np.isfinite(trace.stream_samples[c, f]).all():
                        line.points = _segments(trace.stream_samples[c, f, :, :3])
                        line.visible = True
                    else:
                        line.visible = False
                    cloud = self.nodes.get(f"/world/chunk/particles/{skill}/{label}")
                    if cloud is None:
                        continue
                    if on and self.show_particles.value and np.isfinite(trace.particles[c, f]).all():
                        cloud.points = trace.particles[c, f, ..., :3].reshape(-1, 3).astype(np.float32)
                        cloud.visible = True
                    else:
                        cloud.visible = False
            self.info.content = self._describe(i, c)

    def _describe(self, i: int, c: int) -> str:
        t, m = self.trace, self.trace.meta
        k = int(t.call_skill[c])
        w = t.group_weights()[c]
        rows = [f"| {lab} | " + " | ".join(f"{v:.2f}" for v in w[f]) + " |"
                for f, lab in enumerate(t.labels(k)[: int(t.n_streams[c])])]
        p = t.step_progress[min(i, t.steps - 1)] if t.steps else float("nan")
        head = (f"**{m['task']}** {_method(m)}, seed {m['seed']}: {'success' if m['success'] else 'failure'}  \n"
                f"step {i}/{t.steps}, call {c}, skill {t.skill_names[k]}, progress {p:.2f}")
        extra = ", ".join(f"{key} {m[key]}" for key in ("composer", "weighting") if key in m)
        table = ["", "| stream | pos | rot | grip |", "|---|---|---|---|", *rows]
        return "\n".join([head + (f"  \n{extra}" if extra else ""), *table])

    def stop(self) -> None:
        """Stop the server and free its port."""
        self.server.stop()


def serve(path: Path, host: str = "127.0.0.1", port: int | None = None) -> Viewer:
    """Serve the episodes at ``path`` (an episode file, a cell or a results folder).

    Args:
        path: an episode's ``.npz`` or ``.rrd``, or a folder searched recursively.
        host: the address to bind (loopback by default).
        port: the port; None or 0 picks a free one.

    Returns:
        The running :class:`Viewer`; ``.url`` is its address, ``.stop()`` ends it.
    """
    return Viewer(path, host=host, port=port)
