"""Validation success and chunk error against the training budget, to choose the default (not a test).

    python benchmarks/learning_curve.py --tasks PickCube StackCube PegInsertionSide OpenDrawer \\
        [--budgets 32x64:cosine:500 mlp:cosine:2000 ...] [--episodes 20] [--out docs/tuning/learning_curve.jsonl]

For every (task, width, schedule, steps) it trains the object-frame streams of the task
(one per skill) on 10 demos (seeds from 0) and measures:

- validation success of the object-frame policy on ``--episodes`` validation seeds (from
  5_000, never the evaluation seeds), with a 95% Wilson interval;
- chunk error of each stream on held-out demos (recorded from seed 7_000, inside the
  validation range and past the validation episodes): one sampled chunk per held-out
  step against the demo's commanded chunk, mean position error (mm) and rotation error
  (deg) over the chunk; the same on the training demos shows over-fitting;
- the training seconds of each stream (one thread).

Rows are appended to ``--out`` as JSON lines, one per budget, so an interrupted run
resumes where it stopped. ``--summary`` prints every row of the file, ``--markdown`` the
the table in docs/tuning.md (budgets x tasks; a mean over fewer tasks than the rest is starred).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import time
from pathlib import Path

import torch

from msgbench.data.demos import HELD_OUT_SEED
from msgbench.data.skills import skill_timeouts
from msgbench.policy.baselines import baseline_streams
from msgbench.policy.chunk_error import chunk_errors
from msgbench.policy.network import NetConfig
from msgbench.policy.single import SingleStreamPolicy
from msgbench.policy.store import get_stream
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import TrainConfig
from msgbench.run.stages import EVAL_DTYPE
from msgbench.stats import wilson_interval
from msgbench.tasks.env import make_envs
from msgbench.tasks.recording import get_demos
from msgbench.tasks.registry import get_task
from msgbench.tasks.rollout import VAL_SEED_START, RolloutConfig, run_episodes

DEFAULT_BUDGETS = ["32x64:cosine:500", "32x64:cosine:1000", "32x64:cosine:2000", "32x64:cosine:4000",
                   "64x128:cosine:1000", "64x128:cosine:2000", "32x64:constant:2000"]


MLP = ("mlp",)  # the width token of the MLP velocity network (NetConfig's hidden and layers)


def parse_budget(text: str) -> tuple[tuple, str, int]:
    """"32x64:cosine:2000" -> ((32, 64), "cosine", 2000); "mlp:cosine:2000" -> (("mlp",), ...)."""
    try:
        width, schedule, steps = text.split(":")
        net = MLP if width == "mlp" else tuple(int(w) for w in width.split("x"))
        return net, schedule, int(steps)
    except ValueError:
        raise argparse.ArgumentTypeError(f"budget {text!r} is not WIDTHxWIDTH:SCHEDULE:STEPS or "
                                         "mlp:SCHEDULE:STEPS, for example 32x64:cosine:2000") from None


def net_config(width: tuple) -> NetConfig:
    return NetConfig(kind="mlp") if width == MLP else NetConfig(down_dims=width)


def _order(width: tuple) -> tuple:
    """UNets by width, then the MLP (widths hold ints, the MLP's token a string)."""
    return (width == MLP, () if width == MLP else width)


def chunk_error(model, demos, skill: int, seed: int = 0) -> dict[str, float]:
    """Mean position (mm) and rotation (deg) error of one sampled chunk per demo step
    (10 Euler steps: the protocol of the curve's recorded rows)."""
    e = chunk_errors(model, demos, skill, steps=10, seed=seed)
    return dict(pos_mm=1000 * float(e.pos.mean()), rot_deg=math.degrees(float(e.rot.mean())), samples=len(e))


def measure(spec, demos, held_out, width, schedule, steps, episodes: int) -> dict:
    cfg = StreamConfig(net=net_config(width))
    train = TrainConfig(steps=steps, schedule=schedule)
    streams, per_stream = [], []
    for choice in baseline_streams(spec, "object_frame"):
        t0 = time.perf_counter()
        model, cached = get_stream(demos, choice, cfg, train)
        seconds = None if cached else time.perf_counter() - t0
        model = model.to(EVAL_DTYPE)
        streams.append(model)
        per_stream.append(dict(skill=choice.skill, frame=choice.frame, train_s=seconds,
                               held_out=chunk_error(model, held_out.demos, choice.skill),
                               train_demos=chunk_error(model, demos.demos, choice.skill)))
    timeouts = skill_timeouts([d.skill for d in demos.demos], spec.n_skills)
    seeds = list(range(VAL_SEED_START, VAL_SEED_START + episodes))
    envs = make_envs(spec, len(seeds))
    try:
        eps = run_episodes(spec, envs, SingleStreamPolicy(streams), seeds,
                           RolloutConfig(stop_on_success=True, skill_timeouts=timeouts))
    finally:
        envs.close()
    wins = sum(e.success for e in eps)
    lo, hi = wilson_interval(wins, len(eps))
    return dict(task=spec.name, width=list(width), schedule=schedule, steps=steps, episodes=len(eps),
                successes=wins, success=wins / len(eps), ci=[lo, hi], seeds=[seeds[0], seeds[-1]],
                streams=per_stream)


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def summary(path: Path) -> None:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    print(f"{'task':<18} {'width':>7} {'schedule':>8} {'steps':>6} {'success':>7} {'95% CI':>13} "
          f"{'held-out mm':>11} {'deg':>5} {'train mm':>8} {'train s':>7}")
    for r in sorted(rows, key=lambda r: (r["task"], _order(tuple(r["width"])), r["schedule"], r["steps"])):
        held = [s["held_out"] for s in r["streams"]]
        trn = [s["train_demos"] for s in r["streams"]]
        secs = [s["train_s"] for s in r["streams"] if s["train_s"] is not None]
        mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
        print(f"{r['task']:<18} {'x'.join(map(str, r['width'])):>7} {r['schedule']:>8} {r['steps']:>6} "
              f"{r['success']:>7.2f} [{r['ci'][0]:.2f}, {r['ci'][1]:.2f}] "
              f"{mean([h['pos_mm'] for h in held]):>11.1f} {mean([h['rot_deg'] for h in held]):>5.1f} "
              f"{mean([t['pos_mm'] for t in trn]):>8.1f} {(max(secs) if secs else float('nan')):>7.0f}")


def markdown(path: Path) -> None:
    """Budgets x tasks: validation success [95% CI] and held-out position error (mm), and
    their means over the tasks measured at every budget."""
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    budgets = sorted({(tuple(r["width"]), r["schedule"], r["steps"]) for r in rows},
                     key=lambda b: (b[1] != "cosine", _order(b[0]), b[2]))
    at = {(r["task"], tuple(r["width"]), r["schedule"], r["steps"]): r for r in rows}
    print("| width | schedule | steps | " + " | ".join(tasks) + " | mean success | mean held-out mm |")
    print("|---|---|---|" + "---|" * len(tasks) + "---|---|")
    for width, schedule, steps in budgets:
        cells, succ, err = [], [], []
        for task in tasks:
            r = at.get((task, width, schedule, steps))
            if r is None:
                cells.append("–")
                continue
            mm = sum(s["held_out"]["pos_mm"] for s in r["streams"]) / len(r["streams"])
            cells.append(f"{r['success']:.2f} [{r['ci'][0]:.2f}, {r['ci'][1]:.2f}], {mm:.1f} mm")
            succ.append(r["success"])
            err.append(mm)
        star = "" if len(succ) == len(tasks) else " *"
        print(f"| {'x'.join(map(str, width))} | {schedule} | {steps} | " + " | ".join(cells)
              + f" | {sum(succ) / len(succ):.2f}{star} | {sum(err) / len(err):.1f}{star} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["PickCube", "StackCube", "PegInsertionSide", "OpenDrawer"])
    parser.add_argument("--budgets", nargs="+", type=parse_budget, default=[parse_budget(b) for b in DEFAULT_BUDGETS])
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--held-out", type=int, default=5, help="held-out demos for the chunk error")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("docs/tuning/learning_curve.jsonl"))
    parser.add_argument("--summary", action="store_true", help="print the table of --out and stop")
    parser.add_argument("--markdown", action="store_true", help="print --out as the table of docs/tuning.md and stop")
    args = parser.parse_args()
    if args.summary or args.markdown:
        (markdown if args.markdown else summary)(args.out)
        return
    torch.set_num_threads(1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    done = set()
    if args.out.exists():
        for line in args.out.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                done.add((r["task"], tuple(r["width"]), r["schedule"], r["steps"]))
    commit = _commit()
    for task in args.tasks:
        spec = get_task(task)
        demos = get_demos(spec, args.demos, 0)
        held_out = get_demos(spec, args.held_out, HELD_OUT_SEED)
        for width, schedule, steps in args.budgets:
            if (task, width, schedule, steps) in done:
                continue
            row = measure(spec, demos, held_out, width, schedule, steps, args.episodes)
            row.update(commit=commit, demos=args.demos, held_out_seed=HELD_OUT_SEED)
            with args.out.open("a") as f:
                f.write(json.dumps(row) + "\n")
            print(json.dumps({k: row[k] for k in ("task", "width", "schedule", "steps", "success")}), flush=True)


if __name__ == "__main__":
    main()
