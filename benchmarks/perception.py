"""Frame-estimation latency per policy call, per backbone, beside a composer's chunk latency.

    python benchmarks/perception.py [--task StackCube] [--reads 20] [--repeats 10] [--json]

One read of :class:`~msgbench.perception.source.KeypointFrameSource` = render the RGB-D
camera once + describe the query pixels + match and fit every perceived frame. It runs
at every policy call under ``frame_rule: every_chunk``, and twice per two-skill episode under
the default ``skill_start`` rule. Reads are on fresh resets (seeds 1000...), references
from the task's first demo (seed 0); accuracy is over the accepted estimates.

``dino`` uses real weights when local ones are found (see msgbench.perception.dino);
otherwise it runs msgbench's torch DINOv2 ViT-S/14 with RANDOM weights, for latency only,
and says so.

The composer column times a real ``MSGPolicy.predict`` (two untrained streams of the
default UNet; weights do not change the cost), and a control cycle is one chunk plus
``exec_horizon`` env steps (state only: nothing renders while stepping).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch


def dino_backbone():
    """(backbone, note): real weights if found, else a random ViT-S/14, saying so."""
    from msgbench.perception.dino import MissingWeightsError, load_dino

    try:
        bb = load_dino()
        return bb, f"real weights ({bb.source})"
    except MissingWeightsError:
        return load_dino(allow_random=True), "RANDOM weights (torch DINOv2 ViT-S/14; no local weights)"


def time_reads(spec, demo, backbone, reads: int) -> dict:
    from msgbench.perception.camera import CameraConfig
    from msgbench.perception.metrics import frame_error
    from msgbench.perception.source import KeypointFrameSource
    from msgbench.tasks.env import make_env

    cam = CameraConfig()
    source = KeypointFrameSource.from_demo(spec, demo, backbone, camera=cam)
    env = make_env(spec, variation={"textured": True}, **cam.env_kwargs())
    names = list(source.references)
    rows, errors, accepted = [], [], 0
    try:
        env.reset(seed=999)
        source.reset(env, spec)
        source.read(env, names)  # warm up
        for seed in range(1000, 1000 + reads):
            env.reset(seed=seed)
            source.reset(env, spec)
            t0 = time.perf_counter()
            est = source.read(env, names)
            total = 1000 * (time.perf_counter() - t0)
            rec = source.diagnostics[-1]
            rows.append((rec["render_ms"], rec["describe_ms"], rec["fit_ms"], total))
            for name in names:
                if rec["frames"][name][0]["source"] == "estimate":
                    accepted += 1
                    errors.append(frame_error(est[name][0].numpy(), spec.frame_readers[name](env)[0].numpy()))
        # env steps (no rendering) for the control cycle
        action = torch.zeros(1, 7)
        import msgbench.geometry as g
        from msgbench.tasks.env import root_pose, tcp_pose

        action = g.pose_to_ee_action(tcp_pose(env), root_pose(env), gripper=torch.ones(1, dtype=torch.float64))
        t0 = time.perf_counter()
        for _ in range(40):
            env.step(action.to(torch.float32))
        step_ms = 1000 * (time.perf_counter() - t0) / 40
    finally:
        env.close()
    med = np.median(np.array(rows), 0)
    err = np.array(errors, dtype=float).reshape(-1, 2)
    return {"render_ms": med[0], "describe_ms": med[1], "fit_ms": med[2], "total_ms": med[3], "step_ms": step_ms,
                "accepted": accepted / (reads * len(names)), "frames": len(names),
                "pos_cm": float(np.median(err[:, 0])) if len(err) else float("nan"),
                "rot_deg": float(np.median(err[:, 1])) if len(err) else float("nan"),
                "within": float(((err[:, 0] < 1.5) & (err[:, 1] < 10)).mean()) if len(err) else float("nan")}


def chunk_ms(composers: list[str], repeats: int) -> dict[str, float]:
    sys.path.insert(0, str(Path(__file__).parent))
    from inference import toy_samples  # the composer benchmark's untrained streams

    import msgbench.geometry as g
    from msgbench.compose.config import ComposeConfig
    from msgbench.compose.policy import MSGPolicy
    from msgbench.policy.stream import StreamConfig
    from msgbench.policy.train import build_stream

    dt = torch.float64
    cfg = StreamConfig()
    samples = toy_samples(64, cfg.horizon)
    streams = [build_stream(samples, cfg, frame=f, skill=0, task="bench").eval() for f in ("EE", "cube")]
    ee = g.make_pose(torch.tensor([[0.0, 0.0, 0.3]], dtype=dt), torch.tensor([[0.0, 1.0, 0.0, 0.0]], dtype=dt))
    frames = {"EE": ee.clone(), "cube": g.make_pose(torch.tensor([[0.1, 0.05, 0.02]], dtype=dt),
                                                    g.quat_exp(torch.tensor([[0.0, 0.0, 0.7]], dtype=dt)))}
    grip, skill = torch.ones(1, dtype=dt), torch.zeros(1, dtype=torch.long)
    out = {}
    for name in composers:
        policy = MSGPolicy([streams], ComposeConfig(name, weighting="exponential", steps=10))
        policy.predict(ee, frames, grip, skill=skill)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            policy.predict(ee, frames, grip, skill=skill)
            times.append(1000 * (time.perf_counter() - t0))
        out[name] = statistics.median(times)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="StackCube")
    parser.add_argument("--reads", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--backbones", nargs="+", default=["sift", "dino"])
    parser.add_argument("--composers", nargs="+", default=["ensemble", "flow", "mcmc"])
    parser.add_argument("--exec-horizon", type=int, default=8)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    import cv2

    cv2.setNumThreads(1)
    from msgbench.tasks.recording import get_demos
    from msgbench.tasks.registry import get_task

    spec = get_task(args.task)
    demo = get_demos(spec, 1, 0).demos[0]
    percept, notes = {}, {}
    for name in args.backbones:
        backbone, notes[name] = ("sift", "no weights") if name == "sift" else dino_backbone()
        percept[name] = time_reads(spec, demo, backbone, args.reads)
    chunks = chunk_ms(args.composers, args.repeats)
    step_ms = statistics.median(p["step_ms"] for p in percept.values())
    cycles = {c: ms + args.exec_horizon * step_ms for c, ms in chunks.items()}
    if args.json:
        print(json.dumps({"task": args.task, "perception": percept, "notes": notes, "chunk_ms": chunks,
                          "cycle_ms": cycles, "step_ms": step_ms}, default=float))
        return
    n_frames = next(iter(percept.values()))["frames"]
    print(f"{args.task}: {n_frames} perceived frame(s), {args.reads} reads on fresh resets, 1 torch/cv2 thread\n")
    print(f"{'backbone':<10} {'render':>7} {'describe':>9} {'fit':>7} {'read ms':>8} {'accepted':>9} "
          f"{'pos cm':>7} {'rot deg':>8} {'ok':>5}  weights")
    for name, p in percept.items():
        dino_random = "RANDOM" in notes[name]
        acc = "n/a" if dino_random else f"{p['accepted']:.2f}"
        errs = (("n/a", "n/a", "n/a") if dino_random
                else (f"{p['pos_cm']:.2f}", f"{p['rot_deg']:.1f}", f"{p['within']:.2f}"))
        print(f"{name:<10} {p['render_ms']:>7.1f} {p['describe_ms']:>9.1f} {p['fit_ms']:>7.1f} {p['total_ms']:>8.1f} "
              f"{acc:>9} {errs[0]:>7} {errs[1]:>8} {errs[2]:>5}  {notes[name]}")
    print(f"\nenv step (state only) {step_ms:.2f} ms; control cycle = chunk + {args.exec_horizon} steps")
    print(f"{'composer':<10} {'chunk ms':>9} {'cycle ms':>9} " + " ".join(f"{b + ' +%':>10}" for b in percept))
    for c, ms in chunks.items():
        shares = " ".join(f"{100 * p['total_ms'] / cycles[c]:>9.0f}%" for p in percept.values())
        print(f"{c:<10} {ms:>9.1f} {cycles[c]:>9.1f} {shares}")
    print("\n+% = one read per policy call (frame_rule: every_chunk) over the cycle; goal for sift: <= 50%.")
    print("Under skill_start (the default) a two-skill episode reads twice, whatever its number of calls.")


if __name__ == "__main__":
    main()
