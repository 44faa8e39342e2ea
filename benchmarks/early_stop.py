"""Choose the early-stop rule: held-out error and validation success under a rule against the full budget (not a test).

    python benchmarks/early_stop.py                          # train, record curves, evaluate the full budget
    python benchmarks/early_stop.py --rules 200:0 300:0.02   # replay rules on the curves (no training)
    python benchmarks/early_stop.py --evaluate 300:0.02      # validation success of one rule
    python benchmarks/early_stop.py --summary                # every evaluated rule against the full budget

Per task (default PickCube, StackCube, PegInsertionSide, PlugCharger) it trains the
object-frame streams (one per skill) on 10 demos for the full budget (``TrainConfig``'s
steps), checking the held-out chunk error every ``check_every`` steps on demos no stream
trains on (``HELD_OUT_SEED``), and saves the weights of every check under the cache. The
checks do not change the training (their draws are their own), so what a rule
``PATIENCE:MIN_DELTA`` would return is known from one run: the best check (an improvement
takes at least ``MIN_DELTA`` of the best error off) before the first one ``PATIENCE``
steps past it (``stop_at``, the rule of ``policy.train.train_stream``, which a test holds
them to).

``--rules`` prints, per rule, the training steps it saves and how much higher the kept
weights' held-out error is than the full budget's. ``--evaluate`` runs the rule's kept
weights on the same validation seeds as the full budget (from 5_000, never the
evaluation seeds), so the difference is paired episode by episode. ``--summary`` says for
every evaluated rule whether its success lies inside the full budget's Wilson interval on
every task, and its pooled paired difference. Rows go to ``--out`` (one JSON line per task).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import torch

from msgbench.cache import cache_root
from msgbench.data.dataset import stream_samples
from msgbench.data.demos import HELD_OUT_DEMOS, HELD_OUT_SEED
from msgbench.data.skills import skill_timeouts
from msgbench.policy.baselines import baseline_streams
from msgbench.policy.single import SingleStreamPolicy
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import TrainConfig, build_stream, train_stream
from msgbench.run.stages import EVAL_DTYPE
from msgbench.stats import bootstrap_mean_ci, wilson_interval
from msgbench.tasks.env import make_envs
from msgbench.tasks.recording import get_demos
from msgbench.tasks.registry import get_task
from msgbench.tasks.rollout import VAL_SEED_START, RolloutConfig, run_episodes

sys.path.insert(0, str(Path(__file__).parent))
from learning_curve import _commit  # noqa: E402  (the benchmarks' commit helper)

TASKS = ["PickCube", "StackCube", "PegInsertionSide", "PlugCharger"]


def parse_rule(text: str) -> tuple[int, float]:
    """"300:0.02" -> (300, 0.02): patience in steps, min_delta as a fraction of the best error."""
    try:
        patience, delta = text.split(":")
        return int(patience), float(delta)
    except ValueError:
        raise argparse.ArgumentTypeError(f"rule {text!r} is not PATIENCE:MIN_DELTA, for example 300:0.02") from None


def stop_at(curve: list[tuple[int, float]], patience: int, budget: int, min_delta: float = 0.0) -> tuple[int, int]:
    """(steps run, step of the weights kept) under the rule: ``policy.train.train_stream``'s
    stopping replayed on a recorded curve of (step, held-out error)."""
    best_step, best = 0, float("inf")
    for step, error in curve:
        if error < best * (1 - min_delta):
            best_step, best = step, error
        elif step - best_step >= patience:
            return step, best_step
    return budget, best_step


def _snapshots(task: str, demos: int, budget: int, skill: int, frame: str) -> Path:
    return cache_root() / "benchmarks" / "early_stop" / task / f"demos{demos}-steps{budget}" / f"s{skill}-{frame}"


def _samples(demos, choice, cfg: StreamConfig):
    return stream_samples(demos.demos, choice.skill, choice.frame, cfg.horizon, cfg.frame_rule, choice.context)


def train_curves(task: str, demos_n: int, budget: int) -> tuple[list[dict], list]:
    """Per object-frame stream: its curve (saving every check's weights), and the final EMAs."""
    spec = get_task(task)
    demos, held_out = get_demos(spec, demos_n, 0), get_demos(spec, HELD_OUT_DEMOS, HELD_OUT_SEED)
    cfg, train = StreamConfig(), TrainConfig(steps=budget)
    curves, models = [], []
    for choice in baseline_streams(spec, "object_frame"):
        folder = _snapshots(task, demos_n, budget, choice.skill, choice.frame)
        folder.mkdir(parents=True, exist_ok=True)
        curve = []

        def keep(step, error, ema, curve=curve, folder=folder):
            curve.append((step, error))
            torch.save(ema.state_dict(), folder / f"{step}.pt")

        t0 = time.perf_counter()
        model = train_stream(_samples(demos, choice, cfg), cfg, train, frame=choice.frame, skill=choice.skill,
                             task=task, held_out=_samples(held_out, choice, cfg), on_check=keep)
        seconds = time.perf_counter() - t0
        print(f"  {task} skill {choice.skill} ({choice.frame}): {budget} steps in {seconds:.0f} s", flush=True)
        curves.append(dict(skill=choice.skill, frame=choice.frame, curve=curve, train_s=seconds))
        models.append(model)
    return curves, models


def kept_models(row: dict, kept: list[int]) -> list:
    """The streams of ``row`` with the weights saved at the ``kept`` checks."""
    spec = get_task(row["task"])
    demos = get_demos(spec, row["demos"], 0)
    cfg, models = StreamConfig(), []
    choices = {(x.skill, x.frame): x for x in baseline_streams(spec, "object_frame")}
    for c, step in zip(row["curves"], kept):
        choice = choices[(c["skill"], c["frame"])]
        m = build_stream(_samples(demos, choice, cfg), cfg, frame=c["frame"], skill=c["skill"], task=row["task"])
        folder = _snapshots(row["task"], row["demos"], row["budget"], c["skill"], c["frame"])
        m.load_state_dict(torch.load(folder / f"{step}.pt"))
        models.append(m.eval())
    return models


def success(task: str, demos_n: int, models, episodes: int) -> list[int]:
    """Per validation seed, 1 where the object-frame policy over ``models`` succeeds."""
    spec = get_task(task)
    demos = get_demos(spec, demos_n, 0)
    timeouts = skill_timeouts([d.skill for d in demos.demos], spec.n_skills)
    seeds = list(range(VAL_SEED_START, VAL_SEED_START + episodes))
    envs = make_envs(spec, len(seeds))
    try:
        eps = run_episodes(spec, envs, SingleStreamPolicy([copy.deepcopy(m).to(EVAL_DTYPE) for m in models]), seeds,
                           RolloutConfig(stop_on_success=True, skill_timeouts=timeouts))
    finally:
        envs.close()
    return [int(e.success) for e in eps]


def rule_stops(row: dict, rule: tuple[int, float]) -> list[tuple[int, int]]:
    return [stop_at(c["curve"], rule[0], row["budget"], rule[1]) for c in row["curves"]]


def print_rules(rows: list[dict], rules: list[tuple[int, float]]) -> None:
    """Per rule: steps saved over every stream, and the kept weights' held-out error over the
    full budget's (mean and worst stream)."""
    print(f"{'rule':>10} {'steps saved':>11} {'error vs full: mean':>19} {'worst':>6}   per task: steps saved")
    for rule in rules:
        saved, ratios, per_task = 0, [], []
        total = sum(r["budget"] * len(r["curves"]) for r in rows)
        for r in rows:
            stops = rule_stops(r, rule)
            task_saved = sum(r["budget"] - s for s, _ in stops)
            saved += task_saved
            per_task.append(f"{r['task']} {task_saved / (r['budget'] * len(stops)):.0%}")
            for c, (_, kept) in zip(r["curves"], stops):
                errors = dict(c["curve"])
                ratios.append(errors[kept] / errors[r["budget"]])
        print(f"{rule[0]:>6}:{rule[1]:<4g} {saved / total:>10.0%} {sum(ratios) / len(ratios) - 1:>+18.1%} "
              f"{max(ratios) - 1:>+6.1%}   " + ", ".join(per_task))


def summarise(rows: list[dict]) -> None:
    rules = sorted({k for r in rows for k in r.get("rules", {})}, key=lambda k: parse_rule(k))
    print(f"{'rule':>10} {'steps saved':>11}  " + "  ".join(f"{r['task']:>24}" for r in rows)
          + "   pooled paired delta [95% CI]")
    print(f"{'full':>10} {'0%':>11}  " + "  ".join(f"{_rate(r['full']):>24}" for r in rows))
    for key in rules:
        at = [r["rules"].get(key) for r in rows]
        if any(a is None for a in at):
            print(f"{key:>10} (not evaluated on every task)")
            continue
        steps = sum(s for a in at for s in a["steps"])
        budget = sum(r["budget"] * len(a["steps"]) for r, a in zip(rows, at))
        d, lo, hi = bootstrap_mean_ci([[[x - y for x, y in zip(a["success"], r["full"])]] for r, a in zip(rows, at)])
        inside = all(_inside(a["success"], r["full"]) for r, a in zip(rows, at))
        verdict = "inside every task's interval" if inside else "outside a task's interval"
        print(f"{key:>10} {1 - steps / budget:>10.0%}  " + "  ".join(f"{_rate(a['success']):>24}" for a in at)
              + f"   {d:+.2f} [{lo:+.2f}, {hi:+.2f}]; {verdict}")


def _inside(wins: list[int], full: list[int]) -> bool:
    lo, hi = wilson_interval(sum(full), len(full))
    return lo <= sum(wins) / len(wins) <= hi


def _rate(wins: list[int]) -> str:
    lo, hi = wilson_interval(sum(wins), len(wins))
    return f"{sum(wins) / len(wins):.2f} [{lo:.2f}, {hi:.2f}]"


def _write(path: Path, rows: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=TASKS)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--steps", type=int, default=TrainConfig().steps, help="the full budget")
    parser.add_argument("--rules", nargs="+", type=parse_rule, help="replay these rules on the curves and stop")
    parser.add_argument("--evaluate", type=parse_rule, help="evaluate this rule on every task and stop")
    parser.add_argument("--out", type=Path, default=Path("docs/tuning/early_stop.jsonl"))
    parser.add_argument("--summary", action="store_true", help="print the evaluated rules and stop")
    args = parser.parse_args()
    rows = [json.loads(x) for x in args.out.read_text().splitlines() if x.strip()] if args.out.exists() else []
    if args.summary:
        summarise(rows)
        return
    if args.rules:
        print_rules(rows, args.rules)
        return
    torch.set_num_threads(1)
    if args.evaluate:
        key = f"{args.evaluate[0]}:{args.evaluate[1]:g}"
        for r in rows:
            if key in r.get("rules", {}):
                continue
            stops = rule_stops(r, args.evaluate)
            kept = [k for _, k in stops]
            wins = success(r["task"], r["demos"], kept_models(r, kept), r["episodes"])
            r.setdefault("rules", {})[key] = dict(steps=[s for s, _ in stops], kept=kept, success=wins)
            _write(args.out, rows)
            print(f"{r['task']} {key}: {_rate(wins)} (full {_rate(r['full'])})", flush=True)
        summarise(rows)
        return
    args.out.parent.mkdir(parents=True, exist_ok=True)
    done = {(r["task"], r["demos"], r["budget"]) for r in rows}
    for task in args.tasks:
        if (task, args.demos, args.steps) in done:
            continue
        curves, models = train_curves(task, args.demos, args.steps)
        full = success(task, args.demos, models, args.episodes)
        rows.append(dict(task=task, demos=args.demos, held_out=HELD_OUT_DEMOS, held_out_seed=HELD_OUT_SEED,
                         budget=args.steps, check_every=TrainConfig().check_every, episodes=args.episodes,
                         seeds=[VAL_SEED_START, VAL_SEED_START + args.episodes - 1], curves=curves, full=full,
                         commit=_commit()))
        _write(args.out, rows)
        print(f"{task}: full {_rate(full)}", flush=True)


if __name__ == "__main__":
    main()
