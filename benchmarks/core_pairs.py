"""Do this machine's cores slow each other? A bare training step alone, then in N
processes at once, side by side in one run (not a test).

    python benchmarks/core_pairs.py [--processes 2] [--steps 30]

Each process times ``run.floor.bare_step_seconds`` (the floor's bare forward and backward
of the suites' default stream network, one torch thread, CPU seconds), first alone, then
``--processes`` copies at once. A ratio above 1 is what the floor (measured alone) does
not see when every worker is busy. Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp


def _bare_ms(steps: int) -> float:
    import torch

    from msgbench.policy.stream import StreamConfig
    from msgbench.run.floor import bare_step_seconds

    torch.set_num_threads(1)
    return 1000 * bare_step_seconds(StreamConfig(), 128, steps=steps, repeats=2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--steps", type=int, default=30)
    args = parser.parse_args()
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        alone = pool.apply(_bare_ms, (args.steps,))
    with ctx.Pool(args.processes) as pool:
        together = pool.map(_bare_ms, [args.steps] * args.processes)
    print(f"bare (64, 128) training step, CPU ms: alone {alone:.1f}; {args.processes} at once "
          + ", ".join(f"{t:.1f}" for t in together)
          + f"; ratio {sum(together) / len(together) / alone:.2f}x")


if __name__ == "__main__":
    main()
