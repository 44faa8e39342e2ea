"""Policy calls in float64 against float32 over fixed row blocks, side by side (not a test).

    python benchmarks/eval_dtype.py [--rows 1 8 21 30] [--blocks 16 32] [--repeats 15] [--json]

The default stream UNet (untrained: weights do not change the cost), two streams, one
policy call for ``rows`` episodes, through the production policies: the object-frame
baseline, the MSG ensemble, flow and flow + MCMC (exponential schedule), and the ensemble
with particle_2d at K=8. Each case is timed once per round, round after round, and the
median is reported, so a slow spell of a shared machine hits every case alike.

- ``f64``: streams in float64, networks on the rows as they come (the evaluation before
  ``policy.stream.EVAL_ROWS``);
- ``f32_b<N>``: streams in float32, networks over blocks of exactly N rows (padded), which
  keeps an episode's result independent of its batch (tests/test_batched_eval.py);
- ``f32``: float32 on the rows as they come, for reference (its results depend on the batch).

With ``--json`` the last line holds every median and the ratios ``f64_over_<variant>_<case>``.
"""

from __future__ import annotations

import argparse
import json

import torch
from inference import interleaved_medians, toy_samples

import msgbench.geometry as g
import msgbench.policy.stream as stream_module
from msgbench.compose.config import ComposeConfig
from msgbench.compose.policy import MSGPolicy
from msgbench.policy.single import SingleStreamPolicy
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import build_stream

POLICIES = {
    "object_frame": None,
    "ensemble": ComposeConfig("ensemble", weighting="exponential"),
    "flow": ComposeConfig("flow", weighting="exponential"),
    "mcmc": ComposeConfig("mcmc", weighting="exponential"),
    "particle_2d_k8": ComposeConfig("ensemble", weighting="particle_2d", particles=8),
}


def make_policy(streams, cfg: ComposeConfig | None, dtype: torch.dtype):
    models = [s.to(dtype) for s in streams]
    if cfg is None:
        return SingleStreamPolicy([models[1]], seed=0)
    starts = g.identity_pose(4, dtype=torch.float64) if cfg.particles > 1 else None
    return MSGPolicy([models], cfg, seed=0, start_poses=starts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", type=int, nargs="+", default=[1, 8, 21, 30])
    parser.add_argument("--blocks", type=int, nargs="+", default=[16, 32])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = StreamConfig()
    samples = toy_samples(64, cfg.horizon)
    streams = [build_stream(samples, cfg, frame=f, skill=0, task="bench").eval() for f in ("EE", "cube")]
    variants = {"f64": (torch.float64, None), **{f"f32_b{n}": (torch.float32, n) for n in args.blocks},
                "f32": (torch.float32, None)}  # the last: batch-dependent, for reference
    cases = {}
    for rows in args.rows:
        ee = g.make_pose(torch.tensor([[0.0, 0.0, 0.3]], dtype=torch.float64).expand(rows, 3),
                         torch.tensor([[0.0, 1.0, 0.0, 0.0]], dtype=torch.float64).expand(rows, 4))
        cube = g.make_pose(torch.tensor([[0.1, 0.05, 0.02]], dtype=torch.float64).expand(rows, 3),
                           g.quat_exp(torch.tensor([[0.0, 0.0, 0.7]], dtype=torch.float64)).expand(rows, 4))
        held, grip = {"EE": ee, "cube": cube}, torch.ones(rows, dtype=torch.float64)
        skill = torch.zeros(rows, dtype=torch.long)
        for name, compose_cfg in POLICIES.items():
            for variant, (dtype, block) in variants.items():
                policy = make_policy(streams, compose_cfg, dtype)

                def call(policy=policy, block=block, held=held, grip=grip, skill=skill, rows=rows):
                    stream_module.EVAL_ROWS = block
                    policy.reset(list(range(rows)))
                    with torch.no_grad():
                        policy.predict(held["EE"], held, grip, skill=skill)

                cases[f"{variant}_{name}_r{rows}"] = call
    medians = interleaved_medians(cases, args.repeats)
    print(f"{'policy':16s} {'rows':>4s} " + " ".join(f"{v:>10s}" for v in variants) + "   f64 / each")
    out: dict[str, float] = {f"{k}_ms": v for k, v in medians.items()}
    for rows in args.rows:
        for name in POLICIES:
            ms = [medians[f"{v}_{name}_r{rows}"] for v in variants]
            ratios = [ms[0] / m for m in ms[1:]]
            for v, r in zip(list(variants)[1:], ratios):
                out[f"f64_over_{v}_{name}_r{rows}"] = r
            print(f"{name:16s} {rows:4d} " + " ".join(f"{m:8.1f}ms" for m in ms) + "   "
                  + " ".join(f"{r:5.2f}x" for r in ratios))
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
