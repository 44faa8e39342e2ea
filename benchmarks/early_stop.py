"""Choose the early-stop patience: validation success under each patience against the full budget (not a test).

    python benchmarks/early_stop.py [--tasks PickCube StackCube PegInsertionSide PlugCharger] \\
        [--patience 100 200 300 500 800] [--episodes 30] [--out docs/tuning/early_stop.jsonl]
    python benchmarks/early_stop.py --summary      # the table of --out, and the patience it picks

Per task it trains the object-frame streams (one per skill) on 10 demos for the full
budget (``TrainConfig``'s steps), checking the held-out chunk error every
``check_every`` steps on demos it does not train on (``HELD_OUT_SEED``), and keeps the
weights of every check. The checks do not change the training (their draws are their
own), so the stream that patience P would return is known from one run: the best check
before the first one P steps past it. Each patience's policy and the full budget's are
evaluated on the same validation seeds (from 5_000, never the evaluation seeds), so the
difference is paired episode by episode.

The patience chosen is the smallest whose pooled paired difference to the full budget
has an interval holding 0 and whose success on every task lies inside the full budget's
Wilson interval. One JSON line per task is appended to ``--out`` (a run resumes).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import torch

from msgbench.data.dataset import stream_samples
from msgbench.data.demos import HELD_OUT_DEMOS, HELD_OUT_SEED
from msgbench.data.skills import skill_timeouts
from msgbench.policy.baselines import baseline_streams
from msgbench.policy.single import SingleStreamPolicy
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import TrainConfig, train_stream
from msgbench.run.stages import EVAL_DTYPE
from msgbench.stats import bootstrap_mean_ci, wilson_interval
from msgbench.tasks.env import make_envs
from msgbench.tasks.recording import get_demos
from msgbench.tasks.registry import get_task
from msgbench.tasks.rollout import VAL_SEED_START, RolloutConfig, run_episodes

sys.path.insert(0, str(Path(__file__).parent))
from learning_curve import _commit  # noqa: E402  (the benchmarks' commit helper)

TASKS = ["PickCube", "StackCube", "PegInsertionSide", "PlugCharger"]
PATIENCE = [100, 200, 300, 500, 800]


def stop_at(curve: list[tuple[int, float]], patience: int, budget: int) -> tuple[int, int]:
    """(steps run, step of the weights kept) under ``patience``: the rule of
    ``policy.train.train_stream`` replayed on a recorded curve of (step, held-out error)."""
    best_step, best = 0, float("inf")
    for step, error in curve:
        if error < best:
            best_step, best = step, error
        elif step - best_step >= patience:
            return step, best_step
    return budget, best_step


def trained_curves(spec, demos, held_out, cfg: StreamConfig, train: TrainConfig):
    """Per object-frame stream: (choice, final EMA, curve, {step: weights})."""
    out = []
    for choice in baseline_streams(spec, "object_frame"):
        s = stream_samples(demos.demos, choice.skill, choice.frame, cfg.horizon, cfg.frame_rule, choice.context)
        h = stream_samples(held_out.demos, choice.skill, choice.frame, cfg.horizon, cfg.frame_rule, choice.context)
        curve, states = [], {}

        def keep(step, error, ema, curve=curve, states=states):
            curve.append((step, error))
            states[step] = copy.deepcopy(ema.state_dict())

        t0 = time.perf_counter()
        model = train_stream(s, cfg, train, frame=choice.frame, skill=choice.skill, task=spec.name,
                             held_out=h, on_check=keep)
        print(f"  {spec.name} skill {choice.skill} ({choice.frame}): {train.steps} steps in "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
        out.append((choice, model, curve, states))
    return out


def success(spec, demos, models, episodes: int) -> list[int]:
    """Per validation seed, 1 where the object-frame policy over ``models`` succeeds."""
    timeouts = skill_timeouts([d.skill for d in demos.demos], spec.n_skills)
    seeds = list(range(VAL_SEED_START, VAL_SEED_START + episodes))
    envs = make_envs(spec, len(seeds))
    try:
        eps = run_episodes(spec, envs, SingleStreamPolicy([m.to(EVAL_DTYPE) for m in models]), seeds,
                           RolloutConfig(stop_on_success=True, skill_timeouts=timeouts))
    finally:
        envs.close()
    return [int(e.success) for e in eps]


def measure(task: str, patiences: list[int], episodes: int, demos_n: int, budget: int) -> dict:
    spec = get_task(task)
    demos = get_demos(spec, demos_n, 0)
    held_out = get_demos(spec, HELD_OUT_DEMOS, HELD_OUT_SEED)
    cfg, train = StreamConfig(), TrainConfig(steps=budget)
    streams = trained_curves(spec, demos, held_out, cfg, train)
    full = success(spec, demos, [m for _, m, _, _ in streams], episodes)
    evaluated: dict[tuple[int, ...], list[int]] = {}
    rows = {}
    for p in patiences:
        stops = [stop_at(curve, p, train.steps) for _, _, curve, _ in streams]
        kept = tuple(k for _, k in stops)
        if kept not in evaluated:
            models = []
            for (_, model, _, states), k in zip(streams, kept):
                m = copy.deepcopy(model)
                m.load_state_dict(states[k])
                models.append(m.eval())
            evaluated[kept] = success(spec, demos, models, episodes)
        wins = evaluated[kept]
        rows[str(p)] = dict(steps=[s for s, _ in stops], kept=list(kept), success=wins)
    return dict(task=task, demos=demos_n, held_out=HELD_OUT_DEMOS, held_out_seed=HELD_OUT_SEED,
                budget=train.steps, check_every=train.check_every, episodes=episodes,
                seeds=[VAL_SEED_START, VAL_SEED_START + episodes - 1],
                curves=[dict(skill=c.skill, frame=c.frame, curve=curve) for c, _, curve, _ in streams],
                full=full, patience=rows)


def summarise(rows: list[dict]) -> int | None:
    """Print each patience against the full budget; returns the patience the rule picks."""
    patiences = sorted({int(p) for r in rows for p in r["patience"]})
    chosen = None
    print(f"{'patience':>8} {'steps saved':>11}  " + "  ".join(f"{r['task']:>24}" for r in rows)
          + "   pooled paired delta [95% CI]")
    full = "  ".join(f"{_rate(r['full']):>24}" for r in rows)
    print(f"{'full':>8} {'0%':>11}  {full}")
    for p in patiences:
        at = [r["patience"][str(p)] for r in rows]
        steps = [s for a in at for s in a["steps"]]
        budget = [r["budget"] for r, a in zip(rows, at) for _ in a["steps"]]
        saved = 1 - sum(steps) / sum(budget)
        diffs = [[[a - b for a, b in zip(x["success"], r["full"])]] for r, x in zip(rows, at)]
        d, lo, hi = bootstrap_mean_ci(diffs)
        inside = all(_inside(x["success"], r["full"]) for r, x in zip(rows, at))
        ok = inside and lo <= 0 <= hi
        if ok and chosen is None:
            chosen = p
        print(f"{p:>8} {saved:>10.0%}  " + "  ".join(f"{_rate(x['success']):>24}" for x in at)
              + f"   {d:+.2f} [{lo:+.2f}, {hi:+.2f}]{'' if ok else '  (fails the rule)'}")
    print(f"chosen patience: {chosen}")
    return chosen


def _inside(wins: list[int], full: list[int]) -> bool:
    lo, hi = wilson_interval(sum(full), len(full))
    return lo <= sum(wins) / len(wins) <= hi


def _rate(wins: list[int]) -> str:
    lo, hi = wilson_interval(sum(wins), len(wins))
    return f"{sum(wins) / len(wins):.2f} [{lo:.2f}, {hi:.2f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=TASKS)
    parser.add_argument("--patience", nargs="+", type=int, default=PATIENCE)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--steps", type=int, default=TrainConfig().steps, help="the full budget")
    parser.add_argument("--out", type=Path, default=Path("docs/tuning/early_stop.jsonl"))
    parser.add_argument("--summary", action="store_true", help="print the table of --out and stop")
    args = parser.parse_args()
    rows = [json.loads(x) for x in args.out.read_text().splitlines() if x.strip()] if args.out.exists() else []
    if args.summary:
        summarise(rows)
        return
    torch.set_num_threads(1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    done = {(r["task"], r["demos"], r["budget"]) for r in rows}
    commit = _commit()
    for task in args.tasks:
        if (task, args.demos, args.steps) in done:
            continue
        row = measure(task, args.patience, args.episodes, args.demos, args.steps)
        row["commit"] = commit
        with args.out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        rows.append(row)
        print(f"{task}: full {_rate(row['full'])}", flush=True)
    summarise(rows)


if __name__ == "__main__":
    main()
