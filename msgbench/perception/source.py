"""A keypoint frame source: object frames estimated from the RGB-D camera.

It plugs into :func:`msgbench.tasks.rollout.run_episode` (``frame_source=``) in place of
the simulator's ground truth. At every ``read`` (the rollout reads at the episode's
start, at skill switches, and at every policy call under ``frame_rule: every_chunk``) it
renders the camera once, describes the query pixels once, and for each perceived frame:

1. matches the frame's reference keypoints to the query pixels (descriptor similarity);
2. fits a rigid frame to the matched 3D points with Kabsch inside RANSAC;
3. re-matches inside a ball around each such fit (and around the last good frame), fits
   again, and keeps the fit under which most reference keypoints are found again where
   it predicts them (:meth:`KeypointFrameSource.verify`);
4. accepts it if it has ``min_inliers`` RANSAC inliers and ``min_confidence`` of its
   predicted-visible keypoints are found; otherwise it returns the last good frame of
   this episode and says so in ``diagnostics``.

Frames with no reference (goal markers, frames that are not objects) come from the
simulator and are marked ``ground_truth``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from msgbench.perception.backbones import Backbone, make_backbone
from msgbench.perception.camera import RGBD, CameraConfig, capture, warm_renderer
from msgbench.perception.fit import RigidFit, ransac_rigid
from msgbench.perception.match import match, vote
from msgbench.perception.reference import (
    POSE_CHECK_TOL,
    ObjectReference,
    build_reference,
)
from msgbench.tasks.env import make_env

TABLE_HEIGHT = 0.0  # world z of the table top in every msgbench task


@dataclasses.dataclass
class Query:
    """The described pixels of one image.

    Attributes:
        frame: the image. uv: (N, 2) pixels. world: (N, 3) their world points.
        desc: (N, C) descriptors. index: (H', W') grid cell -> query index, or -1.
        stride: the grid step.
    """

    frame: RGBD
    uv: np.ndarray
    world: np.ndarray
    desc: np.ndarray
    index: np.ndarray
    stride: int

    def nearest(self, uv: np.ndarray) -> np.ndarray:
        """(M,) index of the query pixel nearest each pixel uv (M, 2), or -1 (none there)."""
        s = self.stride
        col = np.round((uv[:, 0] - s // 2) / s).astype(int)
        row = np.round((uv[:, 1] - s // 2) / s).astype(int)
        ok = (col >= 0) & (row >= 0) & (col < self.index.shape[1]) & (row < self.index.shape[0])
        out = np.full(len(uv), -1)
        out[ok] = self.index[row[ok], col[ok]]
        return out


@dataclasses.dataclass
class Estimate:
    """One frame's estimate at one read.

    Attributes:
        pose: (7,) world pose returned (wxyz, metres). source: "estimate", "fallback"
        (the last good frame), "low_confidence" (no good frame yet: the weak estimate is
        returned), or "ground_truth" (no reference for this frame).
        confidence: the fraction of the reference keypoints that the fit predicts visible
        which are found there (see :meth:`KeypointFrameSource.verify`); 0 without a fit.
        inliers, matches: RANSAC inliers and putative matches of the fit.
    """

    pose: np.ndarray
    source: str
    confidence: float = 0.0
    inliers: int = 0
    matches: int = 0

    def summary(self) -> dict[str, Any]:
        return {"source": self.source, "confidence": round(self.confidence, 4), "inliers": self.inliers,
                    "matches": self.matches}


def default_targets(spec, env=None) -> dict[str, str]:
    """Frame name -> env attribute for the spec's frames that are visible actors.

    A frame counts when its reader is :func:`msgbench.tasks.env.actor` (it names its
    attribute) and, given ``env``, that object is not hidden (goal markers are).
    """
    out = {}
    for name, reader in spec.frame_readers.items():
        attr = getattr(reader, "actor", None)
        if attr is None:
            continue
        if env is not None:
            obj = getattr(env.unwrapped, attr, None)
            if obj is None or obj in env.unwrapped._hidden_objects:
                continue
        out[name] = attr
    return out


class KeypointFrameSource:
    """Object frames from keypoints (see the module docstring).

    Args:
        references: frame name -> its reference keypoints.
        backbone: the descriptor backbone the references were made with.
        camera_uid: the env's sensor camera.
        stride: query pixel grid step.
        min_height: query pixels at most this far (m) above the table top are skipped.
        threshold: RANSAC inlier distance (m).
        min_inliers, min_confidence: acceptance of a fit.
        min_score: matching similarity floor.
        verify_score: similarity at which :meth:`verify` counts a keypoint as found.
        orientations_tried: how many of the best-voted reference orientations are matched
            and fitted (the fit with most inliers wins).
        seed: seeds RANSAC, so reads are deterministic.
    """

    def __init__(self, references: Mapping[str, ObjectReference], backbone: Backbone, *,
                 camera_uid: str = "base_camera", stride: int = 3, min_height: float = 0.002,
                 threshold: float = 0.006, min_inliers: int = 10, min_confidence: float = 0.5,
                 min_score: float = 0.5, verify_score: float = 0.7, orientations_tried: int = 2, seed: int = 0):
        self.references = dict(references)
        self.backbone = backbone
        self.camera_uid, self.stride, self.min_height = camera_uid, int(stride), float(min_height)
        self.threshold, self.min_inliers = float(threshold), int(min_inliers)
        self.min_confidence = float(min_confidence)
        self.min_score, self.verify_score = float(min_score), float(verify_score)
        self.orientations_tried, self.seed = int(orientations_tried), int(seed)
        self.spec = None
        self.last_good: dict[str, list[np.ndarray | None]] = {}
        self.diagnostics: list[dict[str, Any]] = []

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_demo(cls, spec, demo, backbone: str | Backbone = "sift", *, camera: CameraConfig | None = None,
                  variation: dict | None = None, targets: Mapping[str, str] | None = None,
                  backbone_options: dict | None = None, **options) -> KeypointFrameSource:
        """References from ``demo``'s first frame, re-rendered in a fresh env.

        Args:
            spec: the task. demo: a :class:`msgbench.data.demos.Demo` (its seed and first
                recorded frame poses are used).
            backbone: a name (``sift``, ``dino``) or a backbone.
            camera: the camera (its ``env_kwargs`` must also make the evaluation env).
            variation: the scene the demos stand for (default ``{"textured": True}``).
            targets: frame name -> env attribute to perceive (default :func:`default_targets`).
            backbone_options: kwargs of :func:`~msgbench.perception.backbones.make_backbone`.
            options: the constructor's keyword options.

        Raises:
            RuntimeError: the re-rendered frame does not reproduce the demo's first state.
        """
        camera = camera or CameraConfig()
        warm_renderer()
        bb = make_backbone(backbone, **(backbone_options or {})) if isinstance(backbone, str) else backbone
        env = make_env(spec, variation={"textured": True} if variation is None else variation, **camera.env_kwargs())
        try:
            env.reset(seed=int(demo.seed))
            targets = dict(targets) if targets is not None else default_targets(spec, env)
            frame = capture(env, camera.uid, segmentation=True)[0]
            refs = {}
            for name, attr in targets.items():
                obj = getattr(env.unwrapped, attr)
                pose = np.asarray(demo.frames[name][0], dtype=np.float64)
                now = spec.frame_readers[name](env)[0].cpu().numpy().astype(np.float64)
                if np.abs(now[:3] - pose[:3]).max() > POSE_CHECK_TOL:
                    raise RuntimeError(
                        f"resetting {spec.name} with the demo's seed {demo.seed} put frame {name!r} at "
                        f"{now[:3].round(4)}, but the demo recorded {pose[:3].round(4)}: was the demo "
                        f"recorded with other variation options?"
                    )
                refs[name] = build_reference(frame, obj, name=name, actor=attr, pose=pose, backbone=bb)
        finally:
            env.close()
        return cls(refs, bb, camera_uid=camera.uid, **options)

    # ------------------------------------------------------------------ FrameSource
    def reset(self, env, spec) -> None:
        self.spec = spec
        self.last_good = {}
        self.diagnostics = []

    def read(self, env, names: Sequence[str], rows: Sequence[int] | None = None) -> dict[str, torch.Tensor]:
        """World poses (len(rows), 7) float64 of the named frames in the episodes ``rows``
        (default: every sub-scene of ``env``); one render per episode for all the frames.

        ``env`` is a rollout batch (``tasks.batch``: ``locate(row) -> (env, index)``) or a
        plain env. Each row keeps its own last good frame, so an episode's estimates do
        not depend on the other rows."""
        locate = getattr(env, "locate", None)
        if locate is None:  # a plain env: its sub-scenes are the rows
            plain = env
            locate = lambda row: (plain, row)  # noqa: E731
            if rows is None:
                rows = range(int(getattr(env.unwrapped, "num_envs", 1)))
        elif rows is None:
            rows = range(env.num_envs)
        rows = [int(r) for r in rows]
        perceived = [n for n in names if n in self.references]
        out: dict[str, torch.Tensor] = {}
        record: dict[str, Any] = {"frames": {}, "rows": rows}
        if perceived:
            record["render_ms"], record["describe_ms"], record["fit_ms"] = 0.0, 0.0, 0.0
            per_env = []
            for row in rows:
                scene, index = locate(row)
                t0 = time.perf_counter()
                frame = capture(scene, self.camera_uid)[index]
                record["render_ms"] += 1000 * (time.perf_counter() - t0)
                per_env.append(self.estimate(frame, perceived, row, record))
            for name in perceived:
                out[name] = torch.as_tensor(np.stack([e[name].pose for e in per_env]), dtype=torch.float64)
                record["frames"][name] = [e[name].summary() for e in per_env]
        for name in names:
            if name not in out:
                out[name] = torch.cat([self.spec.frame_readers[name](locate(r)[0]).to(torch.float64)[locate(r)[1]][None]
                                       for r in rows])
                record["frames"][name] = [{"source": "ground_truth"}] * len(rows)
        self.diagnostics.append(record)
        return out

    # ------------------------------------------------------------------ estimation
    def describe(self, frame: RGBD) -> Query:
        """Grid pixels with depth, above the table top, their world points and descriptors."""
        h, w = frame.depth.shape
        s = self.stride
        rows, cols = np.mgrid[s // 2:h:s, s // 2:w:s]
        uv = np.stack([cols.ravel(), rows.ravel()], -1).astype(np.float64)
        world, valid = frame.lift(uv)
        keep = valid & (world[:, 2] > TABLE_HEIGHT + self.min_height)
        index = np.full(rows.size, -1)
        index[keep] = np.arange(int(keep.sum()))
        uv, world = uv[keep], world[keep]
        desc = self.backbone.describe(frame.rgb, uv) if len(uv) else np.zeros((0, 1), np.float32)
        return Query(frame, uv, world, desc, index.reshape(rows.shape), s)

    def verify(self, ref: ObjectReference, fit: RigidFit, variant: int, query: Query) -> tuple[int, int]:
        """Dense check of a fit: (found, visible) reference keypoints.

        Each reference keypoint is moved by the fit and projected into the image. It is
        visible if the query pixel there lies within ``2 threshold`` of it in 3D (not
        occluded, not off the object), and found if also its descriptor matches at
        ``verify_score`` (reference variants: the fit's orientation and its two neighbours).
        Unlike the RANSAC inliers this uses every keypoint, so it tells apart fits that agree
        with few matches (a cube turned by 180 degrees).
        """
        pts = fit.apply(ref.local)
        q = query.nearest(query.frame.project(pts))
        seen = q >= 0
        seen[seen] = np.linalg.norm(query.world[q[seen]] - pts[seen], axis=1) < 2 * self.threshold
        if not seen.any():
            return 0, 0
        m = np.flatnonzero(seen)
        A = ref.descriptors.shape[0]
        variants = sorted({(variant - 1) % A, variant, (variant + 1) % A})
        sim = np.einsum("amc,mc->am", ref.descriptors[variants][:, m], query.desc[q[m]]).max(0)
        return int((sim >= self.verify_score).sum()), int(seen.sum())

    def estimate(self, frame: RGBD, names: Sequence[str], b: int, record: dict) -> dict[str, Estimate]:
        """Estimates of the frames ``names`` in one env's image (updates ``last_good``)."""
        t0 = time.perf_counter()
        query = self.describe(frame)
        t1 = time.perf_counter()
        out = {}
        for name in names:
            ref = self.references[name]
            slots = self.last_good.setdefault(name, [])
            while len(slots) <= b:
                slots.append(None)
            last = slots[b]
            fit, n_matches, conf = self.fit(ref, query, last)
            inliers = fit.n_inliers if fit is not None else 0
            if fit is not None and inliers >= self.min_inliers and conf >= self.min_confidence:
                est = Estimate(fit.pose(), "estimate", conf, inliers, n_matches)
                slots[b] = est.pose
            elif last is not None:
                est = Estimate(last, "fallback", conf, inliers, n_matches)
            else:
                pose = fit.pose() if fit is not None else np.array([0.0, 0, 0, 1, 0, 0, 0])
                est = Estimate(pose, "low_confidence", conf, inliers, n_matches)
            out[name] = est
        t2 = time.perf_counter()
        record["describe_ms"] += 1000 * (t1 - t0)
        record["fit_ms"] += 1000 * (t2 - t1)
        return out

    def _candidates(self, ref: ObjectReference, query: Query, subset: np.ndarray, extra: list, top: int) -> list:
        """(fit, matches, variant) for each of the ``top`` best-voted orientations, on the
        query pixels ``subset``."""
        desc, world = query.desc[subset], query.world[subset]
        out = []
        for variant in vote(ref.descriptors, desc, top=top):
            m = match(ref.descriptors, desc, variant, min_score=self.min_score)
            fit = ransac_rigid(ref.local[m.ref], world[m.query], threshold=self.threshold,
                               rng=np.random.default_rng(self.seed), extra=extra)
            if fit is not None:
                out.append((fit, len(m), variant))
        return out

    def fit(self, ref: ObjectReference, query: Query, last: np.ndarray | None) -> tuple[RigidFit | None, int, float]:
        """The best fit of one object: global fits, then local ones around them and around
        the last good frame; the one that :meth:`verify` finds most keypoints of wins.

        Returns the fit (or None), its number of putative matches, and its confidence.
        """
        candidates = self._candidates(ref, query, np.ones(len(query.world), bool), [], self.orientations_tried)
        centres = [(f.rotation, f.translation) for f, _, _ in candidates]
        if last is not None:
            centres.append((Rotation.from_quat(last[3:], scalar_first=True), last[:3]))
        for rot, t in centres:
            near = np.linalg.norm(query.world - t, axis=1) < 1.5 * ref.radius + 0.01
            if near.sum() >= 3:
                candidates += self._candidates(ref, query, near, [(rot, t)], 1)
        best, best_n, best_found, best_conf = None, 0, -1, 0.0
        for fit, n, variant in candidates:
            found, visible = self.verify(ref, fit, variant, query)
            if found > best_found:
                best, best_n, best_found, best_conf = fit, n, found, found / max(visible, 1)
        return best, best_n, best_conf
