"""Choose inference options (eta, mcmc_steps, particles, steps) on validation seeds (not a test).

    python benchmarks/tune.py suites/tune.yaml [--workers 2] [--episodes N] [--tasks A,B] \
        [--out docs/tuning/tune.json]

The one way msgbench's inference defaults are chosen. The suite's methods are the grid
(``grid:`` entries); its ``eval.split`` must be ``val`` (seeds from 5_000), so the
evaluation seeds are never seen. The suite runs through the real pipeline (Ray workers,
ManiSkill, the stream cache; resumable, results under ``results/<suite>/``). Then every
grid point gets its success per task, once (Wilson interval) and at the end, and its
score: the mean over tasks of the two, equally weighted (``summarise``). The file
written holds the commit, the seeds, the grid, every result, and per group (methods
alike but for the tuned options) the best point by score. The code's defaults cite it.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from msgbench.provenance import provenance
from msgbench.results import DONE, collect_table
from msgbench.run.lock import LockHeld, RunLock
from msgbench.run.runner import run_plan
from msgbench.stats import wilson_interval
from msgbench.suite.loader import SuiteError, load_suite
from msgbench.suite.plan import make_plan
from msgbench.suite.schema import Method

TUNED = ("eta", "mcmc_steps", "particles", "steps")


def grid_groups(methods: list[Method]) -> list[list[str]]:
    """The methods' labels, grouped by all but the tuned options: each group is one grid."""
    groups: dict[str, list[str]] = {}
    for m in methods:
        rest = m.model_copy(update={o: Method.model_fields[o].default for o in TUNED}).label()
        groups.setdefault(rest, []).append(m.label())
    return list(groups.values())


def _rate(wins: int, n: int) -> float | None:
    return wins / n if n else None


def _tuned_options(cells) -> dict:
    """The tuned options a point ran with, defaults resolved (its label names only the
    options that differ from the defaults of the commit it ran on)."""
    for opts in cells.get("options", []):
        if isinstance(opts, dict):
            return {k: opts[k] for k in TUNED if k in opts}
    return {}


def summarise(table, groups: list[list[str]], tasks: list[str]) -> tuple[list[dict], list[dict]]:
    """Each grid point's success per task, once and at the end, and its score; per group
    the best point by score (ties: the first in grid order).

    The score is the mean over tasks of ManiSkill's two conventions, equally weighted:
    success once alone rewards a point that passes through the goal and cannot hold it
    (an arm that jitters there; docs/tuning.md, "Inference defaults"). Where a cell has no
    success at the end (episodes stopped on success), the score is success once."""
    rows = []
    for label in [m for g in groups for m in g]:
        per_task, wins, n = {}, 0, 0
        for task in tasks:
            cells = table[(table["method"] == label) & (table["task"] == task) & (table["status"] == DONE)]
            w, e = int(cells["successes"].sum()), int(cells["episodes"].sum())
            at_end = None if cells["successes_at_end"].isna().any() else int(cells["successes_at_end"].sum())
            per_task[task] = dict(success=_rate(w, e), successes=w, episodes=e, ci95=list(wilson_interval(w, e)),
                                  success_at_end=None if at_end is None else _rate(at_end, e),
                                  successes_at_end=at_end)
            wins, n = wins + w, n + e
        done = all(v["episodes"] for v in per_task.values())
        once = sum(v["success"] for v in per_task.values()) / len(tasks) if done else None
        end = (sum(v["success_at_end"] for v in per_task.values()) / len(tasks)
               if done and all(v["success_at_end"] is not None for v in per_task.values()) else None)
        score = None if once is None else once if end is None else (once + end) / 2
        rows.append(dict(method=label, options=_tuned_options(table[table["method"] == label]), tasks=per_task,
                         complete=done, mean=once, mean_at_end=end, score=score,
                         pooled_ci95=list(wilson_interval(wins, n))))
    best = []
    for g in groups:
        scored = [r for r in rows if r["method"] in g and r["score"] is not None]
        if len(g) > 1 and scored:
            top = max(scored, key=lambda r: r["score"])  # ties: the first in grid order
            best.append(dict(group=g, best=top["method"], score=top["score"], mean=top["mean"],
                             mean_at_end=top["mean_at_end"]))
    return rows, best


def _pair(once: float | None, end: float | None) -> str:
    return "-" if once is None else f"{once:.2f} / {'-' if end is None else f'{end:.2f}'}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("suite", type=Path)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--tasks", default=None, help="comma-separated subset of the suite's tasks")
    parser.add_argument("--results", type=Path, default=Path("results"))
    parser.add_argument("--out", type=Path, default=None, help="default: docs/tuning/<suite>.json")
    args = parser.parse_args()
    overrides: dict = {}
    if args.episodes:
        overrides["eval"] = {"episodes": args.episodes}
    if args.tasks:
        overrides["tasks"] = args.tasks.split(",")
    try:
        suite = load_suite(args.suite, overrides)
    except SuiteError as e:
        sys.exit(f"error: {e}")
    if suite.eval.split != "val":
        sys.exit(f"error: {args.suite}: eval.split is {suite.eval.split!r}; tuning runs on validation seeds "
                 "only (set eval: {split: val})")
    plan = make_plan(suite)
    suite_dir = args.results / suite.name
    try:  # one writer per results folder, as `msgbench run` takes it
        lock = RunLock(suite_dir).acquire(command=shlex.join(sys.argv))
    except LockHeld as e:
        sys.exit(f"error: {e}")
    with lock:
        summary = run_plan(plan, suite_dir, workers=args.workers, threads=args.threads)
    table = collect_table(suite_dir, plan)
    tasks = [t.name for t in suite.tasks]
    groups = grid_groups(list(suite.methods))
    rows, best = summarise(table, groups, tasks)
    seeds = sorted({s for c in plan.cells for s in c.eval_seeds})
    prov = provenance()
    out = dict(suite=str(args.suite), name=suite.name, commit=prov.get("git", {}).get("commit"),
               dirty=prov.get("git", {}).get("dirty"), cell_commits=sorted({str(c) for c in table["commit"].dropna()}),
               split=suite.eval.split, seeds=[seeds[0], seeds[-1]], episodes=suite.eval.episodes,
               tasks=tasks, demos=suite.demos, train_seeds=suite.seeds, tuned_options=list(TUNED),
               grid=groups, results=rows, best=best, failed_cells=summary.failed)
    path = args.out or Path("docs/tuning") / f"{suite.name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1) + "\n")
    width = max(len(r["method"]) for r in rows)
    print("success once / at the end; score: their mean over tasks")
    print(f"{'method':<{width}}  " + "  ".join(f"{t:>16}" for t in tasks) + "     score")
    for r in rows:
        cells = "  ".join(f"{_pair(v['success'], v['success_at_end']):>16}" for v in r["tasks"].values())
        print(f"{r['method']:<{width}}  {cells}  {'-' if r['score'] is None else round(r['score'], 3):>8}")
    for b in best:
        print(f"best of {len(b['group'])}: {b['best']} (score {b['score']:.3f})")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
