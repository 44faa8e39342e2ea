"""Does bf16 autocast, ``torch.compile`` or fused AdamW pay for training on this CPU?
Side by side in one run (not a test).

    python benchmarks/train_precision.py [--steps 20] [--stream-steps 2000]

Each variant times one training step of the suites' default stream network (forward,
backward and the AdamW step, batch 128, one torch thread, CPU seconds, best of 3 means)
on the same inputs:

- ``float32``: today's step;
- ``bf16 autocast``: the forward under ``torch.autocast("cpu", torch.bfloat16)``;
- ``compile``: the model through ``torch.compile`` (its compile time is timed apart: a
  stream pays it once, so the net gain per stream is ``--stream-steps`` steps saved
  minus it);
- ``fused AdamW``: ``AdamW(fused=True)``.

Every variant other than float32 changes the weights a stream ends with, so keeping one
retrains every stream (a ``TRAIN_VERSION`` bump) and needs the success check of
``docs/tuning.md``; this script measures only whether it pays.
"""

from __future__ import annotations

import argparse
import contextlib
import time

import torch

from msgbench.policy.stream import StreamConfig
from msgbench.run.floor import step_inputs, stream_model


def _step_fn(model, opt, z, t, cond, autocast: bool):
    def step() -> None:
        opt.zero_grad(set_to_none=True)
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if autocast else contextlib.nullcontext()
        with ctx:
            out = model(z, t, cond)
            loss = out.velocity.float().square().mean() + out.progress.float().square().mean() \
                + out.logvar.float().square().mean()
        loss.backward()
        opt.step()
    return step


def _best_ms(step, steps: int, repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        for _ in range(steps):
            step()
        best = min(best, (time.process_time() - t0) / steps)
    return 1000 * best


def measure(steps: int) -> dict[str, tuple[float, float]]:
    """{variant: (ms per step, one-off seconds before the first timed step)}."""
    cfg = StreamConfig()
    z, t, cond = step_inputs(cfg, 128)
    results = {}
    for name, autocast, compiled, fused in [("float32", False, False, False), ("bf16 autocast", True, False, False),
                                            ("compile", False, True, False), ("fused AdamW", False, False, True)]:
        torch.manual_seed(0)
        model = stream_model(cfg).train()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4, fused=fused)
        net = torch.compile(model) if compiled else model
        step = _step_fn(net, opt, z, t, cond, autocast)
        t0 = time.process_time()
        step()  # warm-up (the compile, for the compiled model)
        step()
        once = time.process_time() - t0
        results[name] = (_best_ms(step, steps), once)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20, help="timed steps per repeat")
    parser.add_argument("--stream-steps", type=int, default=2000, help="a stream's training budget, for the net gain")
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = measure(args.steps)
    base_ms, base_once = results["float32"]
    print("(64, 128) training step, batch 128, one thread, CPU ms (best of 3 means):")
    for name, (ms, once) in results.items():
        saved = args.stream_steps * (base_ms - ms) / 1000 - max(0.0, once - base_once)
        print(f"  {name:14s} {ms:7.1f} ms  {base_ms / ms:4.2f}x  warm-up {once:6.1f} s  "
              f"net per {args.stream_steps}-step stream {saved:+7.1f} s")


if __name__ == "__main__":
    main()
