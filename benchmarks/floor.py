"""The bare rates of the estimate's floors on this machine, stored in the cache's rates.json (not a test).

    python benchmarks/floor.py [--tasks PickCube StackCube ...] [--down-dims 64,128 32,64] \
        [--horizon 16] [--batch 128] [--env-steps 200] [--repeats 3] [--json]

Per task: the raw env's steps/s (``run.floor.make_raw_env``: the plain ManiSkill env as
evaluation makes it, one env, stepped with one constant action that holds the TCP; the
best of ``--repeats`` runs of ``--env-steps`` steps after a warm-up). Per training class
(network width x horizon x batch): the FLOPs of one forward and backward of the stream
network, counted by torch's FlopCounterMode, the seconds of a bare forward and backward
(no optimiser, no EMA, no prior draws; the best of ``--repeats`` means of 10 steps), and
their ratio, GFLOP/s. For reference, the GFLOP/s of a 1024 x 1024 float32 matrix product
(what one core reaches on dense work). One torch thread; every time is CPU seconds of
this process (``time.process_time``): one core's work, which other work sharing the
machine does not stretch (``run.floor``). The load average is printed beside them.

What it measures is stored in ``$MSGBENCH_CACHE/rates.json`` (``raw_env_steps_per_s`` per
task, ``train_gflops_per_s`` per training class), averaged with what is stored as a run's
measurements are, replacing values ``validate --measure`` left there. ``msgbench
validate`` prints each stage's floor from them.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch

from msgbench.policy.network import NetConfig
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import TrainConfig
from msgbench.run import floor, rates
from msgbench.tasks.registry import get_task

TASKS = ["PickCube", "StackCube", "PegInsertionSide", "OpenDrawer", "TurnTap", "PlugCharger"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="*", default=TASKS)
    parser.add_argument("--down-dims", nargs="*", default=["64,128", "32,64"],
                        help="UNet widths of the training classes, comma-separated")
    parser.add_argument("--horizon", type=int, default=StreamConfig().horizon)
    parser.add_argument("--batch", type=int, default=TrainConfig().batch)
    parser.add_argument("--env-steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="print every figure as JSON on the last line")
    args = parser.parse_args()
    torch.set_num_threads(1)
    figures: dict = {"load_average": os.getloadavg(), "tasks": {}, "train": {}}
    values: dict[tuple[str, ...], float] = {}
    print(f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())} ({os.cpu_count()} cores), "
          "1 torch thread", flush=True)
    peak = figures["matmul_gflops_per_s"] = max(floor.matmul_gflops() for _ in range(args.repeats))
    print(f"matmul 1024 x 1024 float32: {peak:.1f} GFLOP/s", flush=True)
    for dims in args.down_dims:
        cfg = StreamConfig(horizon=args.horizon, net=NetConfig(down_dims=tuple(int(d) for d in dims.split(","))))
        train = TrainConfig(batch=args.batch)
        cls = rates.train_class(cfg, train)
        flops = floor.train_step_flops(cfg, args.batch)
        seconds = floor.bare_step_seconds(cfg, args.batch, steps=10, warmup=2, repeats=args.repeats)
        gflops = flops / seconds / 1e9
        values[("train_gflops_per_s", cls)] = gflops
        figures["train"][cls] = dict(gflop_per_step=flops / 1e9, bare_step_s=seconds, gflops_per_s=gflops)
        print(f"{cls}: {flops / 1e9:.2f} GFLOP a step (forward+backward), bare step {1000 * seconds:.1f} CPU ms, "
              f"{gflops:.1f} GFLOP/s ({100 * gflops / peak:.0f} % of the matmul's)", flush=True)
    for task in args.tasks:
        spec = get_task(task)
        t0 = time.perf_counter()
        env = floor.make_raw_env(spec)
        made = time.perf_counter() - t0
        try:
            rate = floor.raw_env_steps_per_s(env, args.env_steps, warmup=20, repeats=args.repeats)
        finally:
            env.close()
        values[("raw_env_steps_per_s", task)] = rate
        figures["tasks"][task] = dict(raw_env_steps_per_s=rate, make_env_s=made)
        print(f"{task}: raw env {rate:.0f} steps/s (best of {args.repeats} x {args.env_steps} steps; "
              f"making the env {made:.1f} s)", flush=True)
    rates.update_rates(values)
    print(f"stored in {rates.rates_path()}")
    if args.json:
        print(json.dumps(figures))


if __name__ == "__main__":
    main()
