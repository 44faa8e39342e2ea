"""Choose inference options (eta, mcmc_steps, particles, steps) on validation seeds (not a test).

    python benchmarks/tune.py suites/tune.yaml [--workers 2] [--episodes N] [--tasks A,B] \
        [--out docs/tuning/tune.json]

The one way msgbench's inference defaults are chosen. The suite's methods are the grid
(``grid:`` entries); its ``eval.split`` must be ``val`` (seeds from 5_000), so the
evaluation seeds are never seen. The suite runs through the real pipeline (Ray workers,
ManiSkill, the stream cache; resumable, results under ``results/<suite>/``). Then every
grid point gets its success per task (Wilson interval) and its mean over tasks, and
the file written holds the commit, the seeds, the grid, every result, and per group
(methods alike but for the tuned options) the best point. The code's defaults cite
the file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from msgbench.provenance import provenance
from msgbench.results import DONE, collect_table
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


def summarise(table, groups: list[list[str]], tasks: list[str]) -> tuple[list[dict], list[dict]]:
    rows = []
    for label in [m for g in groups for m in g]:
        per_task, wins, n = {}, 0, 0
        for task in tasks:
            cells = table[(table["method"] == label) & (table["task"] == task) & (table["status"] == DONE)]
            w, e = int(cells["successes"].sum()), int(cells["episodes"].sum())
            per_task[task] = dict(success=w / e if e else None, successes=w, episodes=e,
                                  ci95=list(wilson_interval(w, e)))
            wins, n = wins + w, n + e
        done = all(v["episodes"] for v in per_task.values())
        rows.append(dict(method=label, tasks=per_task, complete=done,
                         mean=sum(v["success"] for v in per_task.values()) / len(tasks) if done else None,
                         pooled_ci95=list(wilson_interval(wins, n))))
    best = []
    for g in groups:
        scored = [r for r in rows if r["method"] in g and r["mean"] is not None]
        if len(g) > 1 and scored:
            top = max(scored, key=lambda r: r["mean"])  # ties: the first in grid order
            best.append(dict(group=g, best=top["method"], mean=top["mean"]))
    return rows, best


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
    print(f"{'method':<{width}}  " + "  ".join(f"{t:>16}" for t in tasks) + "      mean")
    for r in rows:
        cells = "  ".join(f"{v['success']:>16.2f}" if v["success"] is not None else f"{'-':>16}"
                          for v in r["tasks"].values())
        print(f"{r['method']:<{width}}  {cells}  {r['mean'] if r['mean'] is None else round(r['mean'], 3):>8}")
    for b in best:
        print(f"best of {len(b['group'])}: {b['best']} (mean {b['mean']:.3f})")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
