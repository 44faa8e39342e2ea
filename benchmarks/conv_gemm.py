"""Policy calls with float64 convolutions as one matrix product against torch's own
convolution, side by side in one process (not a test).

    python benchmarks/conv_gemm.py [--task PickCube] [--rows 8 30] [--repeats 3]

Streams are the task's MSG streams, untrained (the cost does not depend on the weights),
at the suites' default network in float64, as evaluation runs them; each composer
(ensemble, flow, flow + MCMC, exponential schedule) is called on ``rows`` rows with
``policy.network.Conv1d``'s matrix product and with ``torch.nn.Conv1d``'s forward, in
alternation. Prints the best CPU seconds per call of each, their ratio and the largest
difference of the chunks they return.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch import nn

from msgbench.data.dataset import stream_samples
from msgbench.policy import network
from msgbench.policy.baselines import msg_streams
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import build_stream
from msgbench.run.stages import EVAL_DTYPE, build_policy
from msgbench.suite.schema import EvalOptions, Method
from msgbench.tasks.recording import get_demos
from msgbench.tasks.registry import get_task

PRODUCT = network.Conv1d.forward
TORCH = nn.Conv1d.forward


def call_seconds(policy, rows: int, held, repeats: int) -> tuple[float, torch.Tensor]:
    ee = held["EE"]
    best, out = float("inf"), None
    for _ in range(repeats):
        policy.reset(seeds=list(range(rows)))
        t0 = time.process_time()
        out = policy.predict(ee, held, torch.ones(rows, dtype=EVAL_DTYPE), skill=torch.zeros(rows, dtype=torch.long),
                             episodes=list(range(rows)))
        best = min(best, time.process_time() - t0)
    return best, out.poses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PickCube")
    parser.add_argument("--rows", type=int, nargs="+", default=[8, 30])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    spec = get_task(args.task)
    demos = get_demos(spec, 10, 0)
    cfg = StreamConfig()
    skills = [[build_stream(stream_samples(demos.demos, k, c.frame, cfg.horizon), cfg, frame=c.frame, skill=k,
                            task=spec.name).eval().to(EVAL_DTYPE) for c in choice]
              for k, choice in enumerate(msg_streams(spec))]
    frames = {f for skill in spec.skills for f in skill.stream_frames}
    start = torch.as_tensor(demos.demos[0].ee_pose[0], dtype=EVAL_DTYPE)
    print(f"{spec.name}, network {cfg.net.down_dims}, float64, one thread; CPU s per call (best of {args.repeats})")
    print(f"  {'composer':<9} {'rows':>4} {'torch conv':>10} {'product':>8} {'ratio':>6} {'max diff':>9}")
    for composer in ("ensemble", "flow", "mcmc"):
        policy = build_policy(Method(composer=composer, weighting="exponential"), skills, demos, seed=0,
                              exec_horizon=EvalOptions().exec_horizon)
        for rows in args.rows:
            held = {f: start.expand(rows, 7).clone() for f in frames}
            network.Conv1d.forward = TORCH
            slow, a = call_seconds(policy, rows, held, args.repeats)
            network.Conv1d.forward = PRODUCT
            fast, b = call_seconds(policy, rows, held, args.repeats)
            print(f"  {composer:<9} {rows:>4} {slow:>10.3f} {fast:>8.3f} {slow / fast:>5.2f}x "
                  f"{float((a - b).abs().max()):>9.1e}", flush=True)


if __name__ == "__main__":
    main()
