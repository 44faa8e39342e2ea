"""Choose each task's variation level on the object-frame baseline, on validation seeds (not a test).

    python benchmarks/calibrate_levels.py --next   # the levels the rule still needs, as a run command
    msgbench run suites/calibrate_levels.yaml --tasks ...   # that command (resumable)
    python benchmarks/calibrate_levels.py [suites/calibrate_levels.yaml] [--results results] \
        [--out docs/tuning/variation.json]

The rule reads a task's levels in order and stops at the first one in the band, so a
level is worth running only once every level before it is above the band: ``--next``
prints the run of exactly those (a task's first level not yet measured, where every
level before it is measured and above the band). Run, then ``--next`` again, until it
says nothing is left; the whole suite is at most the union of these runs.

Reads the suite's results (``msgbench.results.collect_table``; it runs nothing) and picks
per task the first level, in ``msgbench.tasks.levels.LEVEL_ORDER`` (default < wide <
wider), whose object-frame success, pooled over training seeds and episodes, lies in
[0.3, 0.7]: a level where the baseline neither always nor never succeeds, so that the
methods can differ. A task where no level does gets ``"none"`` and the measured reason.

The rule reads the object-frame baseline only (simulator frames), never an MSG method,
so the levels are not chosen in MSG's favour: asked to read any other method it refuses.
The suite must be evaluated on validation seeds (``eval: {split: val}``). The file written
holds the commit, the seeds, each level's options and success with its Wilson interval,
and the chosen level.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from msgbench.provenance import provenance
from msgbench.results import DONE, collect_table
from msgbench.stats import wilson_interval
from msgbench.suite.loader import SuiteError, load_suite
from msgbench.suite.plan import make_plan
from msgbench.suite.schema import Method
from msgbench.tasks.levels import LEVEL_ORDER, task_levels

BAND = (0.3, 0.7)
BASELINE = "object_frame"
SUITE = Path("suites/calibrate_levels.yaml")


class NotTheBaseline(ValueError):
    """The rule was asked to read a method other than the object-frame baseline."""


def check_baseline(label: str, method: Method | None) -> None:
    """Refuse any method but the object-frame baseline with the simulator's frames."""
    if method is None or method.baseline != BASELINE or method.frame_source != "sim":
        what = "not a method of the suite" if method is None else (
            f"baseline {method.baseline}" if method.baseline else f"MSG {method.composer}:{method.weighting}")
        if method is not None and method.baseline == BASELINE:
            what = f"the object-frame baseline with {method.frame_source} keypoint frames"
        raise NotTheBaseline(f"the level rule reads the object-frame baseline only (simulator frames), so that "
                             f"levels are never chosen on the methods they compare; {label!r} is {what}")


def level_stats(table, label: str, task: str, level: str) -> dict:
    """One (task, level)'s object-frame success: pooled over its done cells, with Wilson's interval."""
    rows = table[(table["method"] == label) & (table["task"] == task) & (table["level"] == level)]
    done = rows[rows["status"] == DONE]
    wins, n = int(done["successes"].sum()), int(done["episodes"].sum())
    return dict(successes=wins, episodes=n, success=wins / n if n else None, ci95=list(wilson_interval(wins, n)),
                cells=len(rows), cells_done=len(done))


def choose(levels: dict[str, dict], band: tuple[float, float] = BAND) -> tuple[str, str]:
    """(the chosen level or "none", why): the first level, in order, whose success is in the band.
    A level not complete before one is found stops the rule (its success is not known)."""
    lo, hi = band
    for name, s in levels.items():
        if s["cells_done"] < s["cells"] or s["success"] is None:
            return "none", (f"level {name} is not complete ({s['cells_done']} of {s['cells']} cells done); "
                            "run the suite to its end")
        if lo <= s["success"] <= hi:
            return name, f"the first level with success in [{lo:.2f}, {hi:.2f}]: {s['success']:.2f}"
    measured = ", ".join(f"{k} {v['success']:.2f} [{v['ci95'][0]:.2f}, {v['ci95'][1]:.2f}]" for k, v in levels.items())
    rates = [v["success"] for v in levels.values()]
    if all(r > hi for r in rates):
        why = f"every level is above {hi:.2f}"
    elif all(r < lo for r in rates):
        why = f"every level is below {lo:.2f}"
    else:
        why = f"the success steps over [{lo:.2f}, {hi:.2f}] between two levels"
    return "none", f"{why}: {measured}"


def needed_levels(levels: dict[str, dict], band: tuple[float, float] = BAND) -> list[str]:
    """The levels of one task the rule still needs: its first level not yet complete, when
    every level before it is complete and above the band (the rule stops at a level in the
    band, and a level below it means no later level is easier)."""
    lo, hi = band
    for name, s in levels.items():
        if s["cells_done"] < s["cells"] or s["success"] is None:
            return [name]
        if s["success"] <= hi:
            return []
    return []


def select_levels(table, methods: dict[str, Method], label: str, tasks: list[tuple[str, str]],
                  band: tuple[float, float] = BAND) -> dict[str, dict]:
    """Per task: its levels' object-frame success (in level order) and the chosen level.

    table: ``collect_table`` rows (task, level, method, status, successes, episodes);
    methods: label -> Method of the suite; label: the method to read, which must be the
    object-frame baseline; tasks: the suite's (task, level) pairs."""
    check_baseline(label, methods.get(label))
    out: dict[str, dict] = {}
    for task in dict.fromkeys(t for t, _ in tasks):
        present = {lv for t, lv in tasks if t == task}
        order = [lv for lv in LEVEL_ORDER if lv in present]
        options = task_levels(task)
        levels = {lv: dict(options=options.get(lv), **level_stats(table, label, task, lv)) for lv in order}
        chosen, reason = choose(levels, band)
        out[task] = dict(levels=levels, chosen=chosen, reason=reason)
    return out


def _rate(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("suite", type=Path, nargs="?", default=SUITE)
    parser.add_argument("--results", type=Path, default=Path("results"))
    parser.add_argument("--method", default=None, help="the object-frame method's label (default: the suite's one)")
    parser.add_argument("--out", type=Path, default=Path("docs/tuning/variation.json"))
    parser.add_argument("--next", action="store_true", help="print the run of the levels the rule still needs, "
                        "write nothing")
    args = parser.parse_args()
    try:
        suite = load_suite(args.suite)
    except SuiteError as e:
        sys.exit(f"error: {e}")
    if suite.eval.split != "val":
        sys.exit(f"error: {args.suite}: eval.split is {suite.eval.split!r}; levels are chosen on validation seeds "
                 "only (set eval: {split: val})")
    plan = make_plan(suite)
    methods = {m.label(): m for m in suite.methods}
    label = args.method
    if label is None:
        found = [k for k, m in methods.items() if m.baseline == BASELINE and m.frame_source == "sim"]
        if len(found) != 1:
            sys.exit(f"error: {args.suite}: needs exactly one object-frame method (simulator frames), has {found}")
        label = found[0]
    table = collect_table(args.results / suite.name, plan)
    try:
        chosen = select_levels(table, methods, label, [(t.name, t.level) for t in suite.tasks])
    except NotTheBaseline as e:
        sys.exit(f"error: {e}")
    if args.next:
        todo = [t if lv == "default" else f"{t}@{lv}" for t, r in chosen.items()
                for lv in needed_levels(r["levels"])]
        print(f"msgbench run {args.suite} --tasks {','.join(todo)}" if todo
              else "nothing left: every task's level is decided; write the file without --next")
        return
    seeds = sorted({s for c in plan.cells for s in c.eval_seeds})
    prov = provenance()
    out = dict(suite=str(args.suite), name=suite.name, commit=prov.get("git", {}).get("commit"),
               dirty=prov.get("git", {}).get("dirty"),
               cell_commits=sorted({str(c) for c in table["commit"].dropna()}),
               method=label, band=list(BAND), split=suite.eval.split, seeds=[seeds[0], seeds[-1]],
               episodes=suite.eval.episodes, demos=suite.demos, train_seeds=suite.seeds, tasks=chosen)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    for task, r in chosen.items():
        rates = "  ".join(f"{lv} {_rate(s['success'])} (n={s['episodes']})" for lv, s in r["levels"].items())
        print(f"{task:<18} {rates}  ->  {r['chosen']}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
