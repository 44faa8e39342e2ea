"""Inference cost per 16-step chunk, side by side (the paper's Tab. S.1; not a test).

    python benchmarks/inference.py [--repeats 30] [--json]

Same network (the default stream UNet, untrained: weights do not change the cost), same
machine, one chunk for B=1: a single stream, and two streams composed by the ensemble,
flow and flow+MCMC with the exponential schedule, the ensemble with logvar-2D, and the
ensemble with particle-2D at K=16. "net" rows are the bare batched network evaluations
each composer needs, with no composition logic. Effective frequency = 8 / latency.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

import msgbench.geometry as g
from msgbench.compose.policy import MSGPolicy
from msgbench.policy.single import SingleStreamPolicy
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import build_stream
from msgbench.data.dataset import StreamSamples

DT = torch.float64


def toy_samples(n: int, T: int) -> StreamSamples:
    """Random local chunks: enough to fit a stream's statistics; timing ignores the weights."""
    gen = torch.Generator().manual_seed(0)
    q = g.quat_exp(0.2 * torch.randn(n, T, 3, generator=gen, dtype=DT))
    chunk = torch.cat([0.05 * torch.randn(n, T, 3, generator=gen, dtype=DT), q], -1)
    prog = ((torch.arange(T, dtype=DT) + 1) / T).expand(n, T).clone()
    return StreamSamples(obs=chunk[:, 0].clone(), chunk=chunk, gripper=torch.ones(n, T, dtype=DT), progress=prog,
                         gripper_now=torch.ones(n, dtype=DT), frame=g.identity_pose(n, dtype=DT),
                         context=torch.zeros(n, 0, 7, dtype=DT), demo=torch.arange(n),
                         step=torch.zeros(n, dtype=torch.long))


def median_ms(fn, repeats: int) -> float:
    fn()  # warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = StreamConfig()
    samples = toy_samples(64, cfg.horizon)
    streams = [build_stream(samples, cfg, frame=f, skill=0, task="bench").eval() for f in ("EE", "cube")]
    ee = g.make_pose(torch.tensor([[0.0, 0.0, 0.3]], dtype=DT), torch.tensor([[0.0, 1.0, 0.0, 0.0]], dtype=DT))
    cube = g.make_pose(torch.tensor([[0.1, 0.05, 0.02]], dtype=DT), g.quat_exp(torch.tensor([[0.0, 0.0, 0.7]], dtype=DT)))
    frames, grip, skill = {"EE": ee.clone(), "cube": cube}, torch.ones(1, dtype=DT), torch.zeros(1, dtype=torch.long)

    def policy_ms(policy) -> float:
        return median_ms(lambda: policy.predict(ee, frames, grip, skill=skill), args.repeats)

    def net_ms(batch: int, evals: int) -> float:
        """`evals` batched forward calls of each of the 2 streams at batch `batch`."""
        z = torch.randn(batch, cfg.horizon, 8, dtype=DT)
        z[..., 3:7] = z[..., 3:7] / z[..., 3:7].norm(dim=-1, keepdim=True)
        t = torch.full((batch,), 0.5, dtype=DT)
        conds = [s.condition(ee.expand(batch, 7), grip.expand(batch)) for s in streams]

        @torch.no_grad()
        def run():
            for _ in range(evals):
                for s, c in zip(streams, conds):
                    s(z, t, c)

        return median_ms(run, args.repeats)

    steps, mcmc = 10, 3
    out = {
        "single_ms": policy_ms(SingleStreamPolicy([streams[0]], steps=steps)),
        "ensemble_ms": policy_ms(MSGPolicy([streams], "ensemble", "exponential", steps=steps)),
        "flow_ms": policy_ms(MSGPolicy([streams], "flow", "exponential", steps=steps)),
        "mcmc_ms": policy_ms(MSGPolicy([streams], "mcmc", "exponential", steps=steps, mcmc_steps=mcmc)),
        "logvar_ms": policy_ms(MSGPolicy([streams], "ensemble", "logvar_2d", steps=steps)),
        "particle_ms": policy_ms(MSGPolicy([streams], "ensemble", "particle_2d", steps=steps, particles=16)),
        # final heads: one more evaluation per stream at t = 1
        "ensemble_net_ms": net_ms(1, steps + 1),
        "flow_net_ms": net_ms(1, steps + 1),
        "mcmc_net_ms": net_ms(1, steps * (mcmc + 1) + 1),
    }
    if args.json:
        print(json.dumps({k: round(v, 3) for k, v in out.items()}))
        return
    print(f"{'method':<22} {'ms/chunk':>9} {'Hz (T_a=8)':>11}")
    for k, v in out.items():
        print(f"{k[:-3]:<22} {v:>9.2f} {8000 / v:>11.1f}")
    r = out
    print(f"\nensemble / (F x single)  {r['ensemble_ms'] / (2 * r['single_ms']):.2f}  (target <= 1.10)")
    print(f"ensemble / its net       {r['ensemble_ms'] / r['ensemble_net_ms']:.2f}  (target <= 1.10)")
    print(f"flow / its net           {r['flow_ms'] / r['flow_net_ms']:.2f}  (target <= 1.15)")
    print(f"mcmc / its net           {r['mcmc_ms'] / r['mcmc_net_ms']:.2f}  (target <= 1.15)")
    print(f"flow / ensemble          {r['flow_ms'] / r['ensemble_ms']:.2f}  (target <= 1.15)")
    print(f"mcmc / flow              {r['mcmc_ms'] / r['flow_ms']:.2f}  (target <= 4.2)")
    print(f"particle(K=16)/ensemble  {r['particle_ms'] / r['ensemble_ms']:.2f}  (target <= 4.5)")


if __name__ == "__main__":
    main()
