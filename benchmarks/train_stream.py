"""Time to train one stream on N demos with the default config, and its parameter count (not a test).

    python benchmarks/train_stream.py [--task PickCube] [--demos 10] [--steps N] [--kind unet|mlp]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

from msgbench.data.dataset import stream_samples
from msgbench.policy.network import NetConfig
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import TrainConfig, build_stream, flow_loss, train_stream
from msgbench.tasks.recording import get_demos
from msgbench.tasks.registry import get_task


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PickCube")
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--skill", type=int, default=1)
    parser.add_argument("--steps", type=int, default=TrainConfig().steps)
    parser.add_argument("--kind", default="unet", choices=["unet", "mlp"])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    spec = get_task(args.task)
    demos = get_demos(spec, args.demos, 0)
    frame = spec.skills[args.skill].stream_frames[-1]
    cfg = StreamConfig(net=NetConfig(kind=args.kind))
    samples = stream_samples(demos.demos, args.skill, frame, cfg.horizon)
    train = dataclasses.replace(TrainConfig(), steps=args.steps)
    untrained = build_stream(samples, cfg, frame=frame, skill=args.skill, task=spec.name)
    params = sum(p.numel() for p in untrained.parameters())
    t0 = time.perf_counter()
    model = train_stream(samples, cfg, train, frame=frame, skill=args.skill, task=spec.name)
    secs = time.perf_counter() - t0
    print(f"{spec.name} skill {args.skill} frame {frame}: {len(samples)} samples from {args.demos} demos")
    print(f"net {args.kind} {cfg.net.down_dims if args.kind == 'unet' else cfg.net.hidden}: {params:,} parameters")
    print(f"train {train.steps} steps x batch {train.batch}: {secs:.1f} s ({1000 * secs / train.steps:.1f} ms/step, "
          f"{args.threads} thread)")
    print(f"flow loss: untrained {flow_loss(untrained, samples):.3f} -> trained {flow_loss(model, samples):.3f}")


if __name__ == "__main__":
    main()
