"""Inference cost per 16-step chunk, side by side (the paper's Tab. S.1; not a test).

    python benchmarks/inference.py [--repeats 30] [--json] [--impl fused|reference|both] [--eval-modes]

Same network (the default stream UNet, untrained: weights do not change the cost), same
machine, one chunk for B=1: a single stream, and two streams composed by the ensemble,
flow and flow+MCMC with the exponential schedule, the ensemble with logvar-2D, and the
ensemble with particle-2D at K=16. "net" rows are the bare batched network evaluations
each composer needs, with no composition logic. Effective frequency = 8 / latency.

Every case is timed once per round, round after round (``--repeats`` rounds), and the
median per case is reported: on a shared machine a slow spell then hits every case alike.
``--impl both`` adds the reference backend (``*_ref_ms``) to the same rounds;
``--eval-modes`` times the ways of evaluating the two streams (``compose.batched``).
``--split`` also times the network calls inside each MSG call (``*_in_net_ms``): total /
in-network is the composition overhead measured within the same calls, which a busy
machine disturbs less than a ratio of two separately timed cases.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import statistics
import time

import torch

import msgbench.geometry as g
from msgbench.compose.batched import EVAL_MODES, evaluate_fields
from msgbench.compose.config import ComposeConfig
from msgbench.compose.policy import MSGPolicy
from msgbench.compose.streams import from_stream_model
from msgbench.data.dataset import StreamSamples
from msgbench.policy.single import SingleStreamPolicy
from msgbench.policy.stream import StreamConfig, StreamModel
from msgbench.policy.train import build_stream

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


class NetClock:
    """Seconds spent inside StreamModel.forward / forward_heads while active (benchmark only)."""

    def __init__(self):
        self.seconds = 0.0

    @contextlib.contextmanager
    def active(self):
        originals = {name: getattr(StreamModel, name) for name in ("forward", "forward_heads")}

        def timed(fn):
            @functools.wraps(fn)
            def run(*a, **kw):
                t0 = time.perf_counter()
                try:
                    return fn(*a, **kw)
                finally:
                    self.seconds += time.perf_counter() - t0
            return run

        for name, fn in originals.items():
            setattr(StreamModel, name, timed(fn))
        try:
            yield self
        finally:
            for name, fn in originals.items():
                setattr(StreamModel, name, fn)


def interleaved_medians(cases: dict, repeats: int, split: tuple[str, ...] = ()) -> dict[str, float]:
    """Median ms per case, timing each case once per round; for the cases in ``split`` also
    the ms spent inside the networks during the same calls (``<case>_in_net``)."""
    for fn in cases.values():
        fn()  # warm up
    times: dict[str, list[float]] = {name: [] for name in cases}
    inside: dict[str, list[float]] = {name: [] for name in split}
    clock = NetClock()
    for _ in range(repeats):
        for name, fn in cases.items():
            with clock.active() if name in split else contextlib.nullcontext():
                clock.seconds = 0.0
                t0 = time.perf_counter()
                fn()
                times[name].append(1000 * (time.perf_counter() - t0))
                if name in split:
                    inside[name].append(1000 * clock.seconds)
    out = {name: statistics.median(ts) for name, ts in times.items()}
    for name, ts in inside.items():  # the median ratio, then scaled back to ms
        out[name.replace("_ms", "_in_net_ms")] = out[name] * statistics.median(
            [i / t for i, t in zip(ts, times[name])])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--impl", choices=("fused", "reference", "both"), default="fused")
    parser.add_argument("--eval-modes", action="store_true", help="also time loop vs vmap stream evaluation")
    parser.add_argument("--split", action="store_true", help="also time the network calls inside each MSG call")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = StreamConfig()
    samples = toy_samples(64, cfg.horizon)
    streams = [build_stream(samples, cfg, frame=f, skill=0, task="bench").eval() for f in ("EE", "cube")]
    ee = g.make_pose(torch.tensor([[0.0, 0.0, 0.3]], dtype=DT), torch.tensor([[0.0, 1.0, 0.0, 0.0]], dtype=DT))
    cube = g.make_pose(torch.tensor([[0.1, 0.05, 0.02]], dtype=DT),
                       g.quat_exp(torch.tensor([[0.0, 0.0, 0.7]], dtype=DT)))
    frames, grip, skill = {"EE": ee.clone(), "cube": cube}, torch.ones(1, dtype=DT), torch.zeros(1, dtype=torch.long)

    def policy_case(policy):
        return lambda: policy.predict(ee, frames, grip, skill=skill)

    def net_case(batch: int, evals: int, heads: int = 0):
        """`evals` batched forward calls of each of the 2 streams at batch `batch`, then `heads`
        calls of their heads alone (``StreamModel.forward_heads``)."""
        z = torch.randn(batch, cfg.horizon, 8, dtype=DT)
        z[..., 3:7] = z[..., 3:7] / z[..., 3:7].norm(dim=-1, keepdim=True)
        t = torch.full((batch,), 0.5, dtype=DT)
        conds = [s.condition(ee.expand(batch, 7), grip.expand(batch)) for s in streams]

        @torch.no_grad()
        def run():
            for _ in range(evals):
                for s, c in zip(streams, conds):
                    s(z, t, c)
            for _ in range(heads):
                for s, c in zip(streams, conds):
                    s.forward_heads(z, t, c)

        return run

    def eval_case(K: int, mode: str):
        """One evaluation of both streams through ``evaluate_fields`` at K particles."""
        fs = [from_stream_model(s, cube, g.to_local(ee, cube), grip) for s in streams]
        z = fs[0].sample_prior_world(K, torch.Generator().manual_seed(0))
        zm = torch.stack([f.to_model(z) for f in fs], dim=-2).float()
        t = torch.tensor(0.5)
        return torch.no_grad()(lambda: evaluate_fields(fs, zm, t, mode))

    steps, mcmc = 10, 3
    cases = {}
    impls = {"fused": [""], "reference": ["_ref"], "both": ["", "_ref"]}[args.impl]
    for tag in impls:
        impl = "reference" if tag else "fused"

        def msg(composer, weighting, impl=impl, **kw):
            cfg = ComposeConfig(composer, weighting=weighting, steps=steps, **kw)
            return policy_case(MSGPolicy([streams], cfg, impl=impl))

        cases.update({
            f"ensemble{tag}_ms": msg("ensemble", "exponential"),
            f"flow{tag}_ms": msg("flow", "exponential"),
            f"mcmc{tag}_ms": msg("mcmc", "exponential", mcmc_steps=mcmc),
            f"logvar{tag}_ms": msg("ensemble", "logvar_2d"),
            f"particle{tag}_ms": msg("ensemble", "particle_2d", particles=16),
        })
    cases["single_ms"] = policy_case(SingleStreamPolicy([streams[0]], steps=steps))
    # final heads: one more evaluation per stream at t = 1
    cases["ensemble_net_ms"] = net_case(1, steps + 1)
    cases["flow_net_ms"] = net_case(1, steps + 1)
    cases["mcmc_net_ms"] = net_case(1, steps * (mcmc + 1) + 1)
    cases["particle_net_ms"] = net_case(16, steps + 1)
    # what the composers run: at t = 1 only the heads are read, so only they are evaluated
    cases["ensemble_min_net_ms"] = net_case(1, steps, heads=1)
    cases["mcmc_min_net_ms"] = net_case(1, steps * (mcmc + 1), heads=1)
    if args.eval_modes:
        for K in (1, 16):
            for mode in EVAL_MODES:
                cases[f"eval_{mode}_K{K}_ms"] = eval_case(K, mode)
    msg_cases = tuple(n for n in cases if n.split("_")[0] in ("ensemble", "flow", "mcmc", "logvar", "particle")
                      and "net" not in n)
    out = interleaved_medians(cases, args.repeats, msg_cases if args.split else ())
    if args.json:
        print(json.dumps({k: round(v, 3) for k, v in out.items()}))
        return
    print(f"{'method':<22} {'ms/chunk':>9} {'Hz (T_a=8)':>11}")
    for k, v in out.items():
        print(f"{k[:-3]:<22} {v:>9.2f} {8000 / v:>11.1f}")
    r = out
    if "ensemble_ms" not in r:
        return
    print(f"\nensemble / (F x single)  {r['ensemble_ms'] / (2 * r['single_ms']):.2f}  (target <= 1.10)")
    print(f"ensemble / its net       {r['ensemble_ms'] / r['ensemble_net_ms']:.2f}  (target <= 1.10)")
    print(f"flow / its net           {r['flow_ms'] / r['flow_net_ms']:.2f}  (target <= 1.15)")
    print(f"mcmc / its net           {r['mcmc_ms'] / r['mcmc_net_ms']:.2f}  (target <= 1.15)")
    print(f"particle / its net       {r['particle_ms'] / r['particle_net_ms']:.2f}")
    print(f"ensemble / min net       {r['ensemble_ms'] / r['ensemble_min_net_ms']:.2f}  (t = 1: heads only)")
    print(f"flow / min net           {r['flow_ms'] / r['ensemble_min_net_ms']:.2f}")
    print(f"mcmc / min net           {r['mcmc_ms'] / r['mcmc_min_net_ms']:.2f}")
    for name in msg_cases if args.split else ():
        print(f"{name[:-3] + ' / in-call net':<24} {r[name] / r[name.replace('_ms', '_in_net_ms')]:.2f}")
    if "ensemble_ref_ms" in r:
        for name in ("ensemble", "flow", "mcmc", "logvar", "particle"):
            print(f"{name + ' ref / fused':<24} {r[name + '_ref_ms'] / r[name + '_ms']:.2f}")
    print(f"flow / ensemble          {r['flow_ms'] / r['ensemble_ms']:.2f}  (target <= 1.15)")
    print(f"mcmc / flow              {r['mcmc_ms'] / r['flow_ms']:.2f}  (target <= 4.2)")
    print(f"particle(K=16)/ensemble  {r['particle_ms'] / r['ensemble_ms']:.2f}  (target <= 4.5)")


if __name__ == "__main__":
    main()
