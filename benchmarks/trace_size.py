"""What the scene and the camera add to a traced episode: file sizes and time.

    python benchmarks/trace_size.py [--tasks PickCube StackCube PegInsertionSide] [--json]

Each task's second expert demo is replayed (a real ManiSkill episode, no training) three
ways: a plain trace (the frames, chunks and weights), with the scene
(``record_scene``: every body's mesh once and its pose per step) and with the scene and
camera images (``record_camera``, a ``CAMERA_SIZE`` square image per step in a
render-capable env). Per way: the rollout's wall time, ``record_episode``'s time (the
``.rrd`` and the ``.npz``) and both files' sizes. A first episode of each way is run and
thrown away, so one-off costs (the render twin that gives the colours, about 1 to 3 s;
the renderer's shader compilation before the first image, about 8 to 16 s on lavapipe)
are reported apart, as ``first_extra_s``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def measure(task: str, root: Path) -> list[dict]:
    import torch

    from msgbench.policy.replay import DemoReplayPolicy
    from msgbench.tasks.env import make_env
    from msgbench.tasks.recording import get_demos
    from msgbench.tasks.registry import get_task
    from msgbench.tasks.rollout import RolloutConfig, run_episode
    from msgbench.tasks.scene_meshes import camera_env_kwargs
    from msgbench.viz.record import record_episode

    torch.set_num_threads(1)
    spec = get_task(task)
    demo = get_demos(spec, 2, 0, root=root / "cache").demos[1]
    rows = []
    for way, scene, camera in (("plain", False, False), ("scene", True, False), ("scene+camera", True, True)):
        env = make_env(spec, render=camera, **(camera_env_kwargs() if camera else {}))
        cfg = RolloutConfig(stop_on_success=True, record_objects=True, record_chunks=True, record_scene=scene,
                            record_camera=camera)
        try:
            times = []
            for attempt in range(2):  # the first one pays the one-off costs
                t0 = time.perf_counter()
                ep = run_episode(spec, env, DemoReplayPolicy(demo), demo.seed, cfg)
                t1 = time.perf_counter()
                path = record_episode(ep, spec, root / task / way / f"ep{attempt}.rrd")
                times.append((t1 - t0, time.perf_counter() - t1))
        finally:
            env.close()
        (roll0, _), (roll, rec) = times
        rows.append(dict(task=task, way=way, steps=ep.steps, bodies=len(ep.scene_meshes or {}),
                         vertices=sum(len(m["vertices"]) for m in (ep.scene_meshes or {}).values()),
                         rollout_s=roll, record_s=rec, first_extra_s=roll0 - roll,
                         rrd_kb=path.stat().st_size / 1e3, npz_kb=path.with_suffix(".npz").stat().st_size / 1e3))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["PickCube", "StackCube", "PegInsertionSide"])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="msgbench-trace-size-") as tmp:
        rows = [r for task in args.tasks for r in measure(task, Path(tmp))]
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    print("| task | trace | steps | bodies (vertices) | rollout s | record s | .rrd kB | .npz kB "
          "| first episode extra s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['way']} | {r['steps']} | {r['bodies']} ({r['vertices']}) | {r['rollout_s']:.2f} | "
              f"{r['record_s']:.2f} | {r['rrd_kb']:.0f} | {r['npz_kb']:.0f} | {r['first_extra_s']:.1f} |")


if __name__ == "__main__":
    main()
