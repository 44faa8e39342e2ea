"""The paper's tables from a suite's cells: methods x tasks, composer x weighting, ablation
deltas, data scaling. Every number carries its episode count and a 95% interval: Wilson
for one task's pooled episodes (a bootstrap of 2 all-failed episodes would claim [0, 0]),
a bootstrap for averages over tasks and for deltas. Failed and missing cells are marked,
so a partial run still gives a table.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd

from msgbench.compose.config import COMPOSER_RULES
from msgbench.frames import EE_FRAME
from msgbench.provenance import short
from msgbench.results import DONE, FAILED, cell_dir, collect_table
from msgbench.stats import (
    bootstrap_delta_ci,
    bootstrap_mean_ci,
    mover_difference,
    newcombe_interval,
    wilson_interval,
)
from msgbench.suite.plan import Plan
from msgbench.suite.schema import Method
from msgbench.tasks.levels import DEFAULT as DEFAULT_LEVEL
from msgbench.tasks.levels import LEVEL_SEP
from msgbench.tasks.registry import get_task

#: The two success conventions of ManiSkill: at any step (the headline, as in RLBench where
#: an episode ends on success) and at the episode's last step.
METRICS = ("success", "success_at_end")

ABLATION_OPTIONS = ("prior", "sample_matching", "condition", "mcmc_steps", "steps", "eta",
                    "normalise_weights", "particles")


def multi_object(task: str) -> bool:
    """The paper's split: a multi-object task has a skill that involves two objects.
    ``task``: a task's name or its table label (``PickCube@wide``)."""
    skills = get_task(task.partition(LEVEL_SEP)[0]).skills
    return any(len([f for f in s.stream_frames if f != EE_FRAME]) >= 2 for s in skills)


@dataclasses.dataclass
class Stat:
    """A success rate over seeds (and tasks): mean, std over seeds, bootstrap interval, episodes."""

    mean: float
    lo: float
    hi: float
    std: float
    episodes: int
    seeds: int
    failed: int = 0
    missing: int = 0

    def text(self, with_std: bool = True) -> str:
        if self.episodes == 0:
            return "failed" if self.failed else "–"
        s = f"{self.mean:.2f}"
        if with_std and self.seeds > 1:
            s += f" ± {self.std:.2f}"
        s += f" [{self.lo:.2f}, {self.hi:.2f}] (n={self.episodes})"
        if self.failed or self.missing:
            s += " *"
        return s


class Results:
    """A suite's cells with their episodes, grouped the ways the tables need."""

    def __init__(self, plan: Plan, suite_dir: Path):
        self.plan, self.suite_dir = plan, Path(suite_dir)
        self.table = collect_table(suite_dir, plan)  # every cell verified: ChecksumError names a damaged file
        # a task at a level is its own column: its label, PickCube@wide (the default level: the name)
        leveled = self.table["level"] != DEFAULT_LEVEL
        self.table.loc[leveled, "task"] = self.table.loc[leveled, "task"] + LEVEL_SEP + self.table.loc[leveled, "level"]
        self.methods = {c.method.label(): c.method for c in plan.cells}
        self.episodes: dict[str, np.ndarray] = {}
        self.at_end: dict[str, np.ndarray] = {}  # cells whose episodes ran to their budget
        self.scenes: dict[str, np.ndarray] = {}  # each episode's evaluation seed: what pairs two methods
        self.frame_errors: dict[str, pd.DataFrame] = {}  # keypoint cells: per-episode frame errors
        for key, status in zip(self.table["key"], self.table["status"]):
            if status == DONE:
                ep = pd.read_parquet(cell_dir(suite_dir, key) / "episodes.parquet")
                self.episodes[key] = ep["success"].to_numpy(dtype=float)
                self.scenes[key] = ep["seed"].to_numpy()
                if "success_at_end" in ep and ep["success_at_end"].notna().all():
                    self.at_end[key] = ep["success_at_end"].to_numpy(dtype=float)
                if "frame_pos_cm" in ep:
                    self.frame_errors[key] = ep.filter(like="frame_")
        self.variations = list(plan.suite.variations)

    @property
    def tasks(self) -> list[str]:
        """Their labels (the name, with ``@level`` for a task at a level), in the suite's order."""
        present = set(self.table["task"])
        return [t.label for t in self.plan.suite.tasks if t.label in present]

    @property
    def demo_counts(self) -> list[int]:
        return sorted(set(int(n) for n in self.table["demos"]))

    def _rows(self, method: str, tasks: list[str], demos: int, variation: str | None) -> pd.DataFrame:
        variation = variation or self.variations[0]
        return self.table[(self.table["method"] == method) & self.table["task"].isin(tasks)
                          & (self.table["demos"] == demos) & (self.table["variation"] == variation)]

    def _episodes(self, metric: str) -> dict[str, np.ndarray]:
        if metric not in METRICS:
            raise ValueError(f"unknown metric {metric!r}; allowed: {', '.join(METRICS)}")
        return self.episodes if metric == "success" else self.at_end

    def groups(self, method: str, tasks: list[str], demos: int, variation: str | None = None,
               metric: str = "success") -> list[list[np.ndarray]]:
        """Episode outcomes per task (that has any), per seed: the nested input of the bootstraps."""
        episodes, rows = self._episodes(metric), self._rows(method, tasks, demos, variation)
        out = [[episodes[k] for k in rows.loc[rows["task"] == task, "key"] if k in episodes] for task in tasks]
        return [g for g in out if g]

    def paired_differences(self, a: str, b: str, tasks: list[str], demos: int,
                           variation: str | None = None, demos_b: int | None = None,
                           other: Results | None = None) -> list[list[np.ndarray]] | None:
        """Per task, per training seed: method a's episode outcomes minus b's on the same
        evaluation scenes, the nested input of a paired bootstrap. None unless every finished
        cell of either method has a partner with the same scenes (then the deltas are unpaired).
        ``demos_b``: b's demo count, where it is not a's (data scaling's claims); ``other``:
        the results b's cells come from, where they are another suite's (``against_table``)."""
        out = []
        sides = ((self, a, demos), (other or self, b, demos if demos_b is None else demos_b))
        for task in tasks:
            cells = []
            for r, method, n in sides:
                rows = r._rows(method, [task], n, variation)
                cells.append({seed: key for seed, key in zip(rows["seed"], rows["key"]) if key in r.episodes})
            if set(cells[0]) != set(cells[1]):
                return None
            diffs = []
            for seed in sorted(cells[0]):
                (ra, ka), (rb, kb) = (sides[0][0], cells[0][seed]), (sides[1][0], cells[1][seed])
                ia, ib = np.argsort(ra.scenes[ka]), np.argsort(rb.scenes[kb])
                if not np.array_equal(ra.scenes[ka][ia], rb.scenes[kb][ib]):
                    return None
                diffs.append(ra.episodes[ka][ia] - rb.episodes[kb][ib])
            if diffs:
                out.append(diffs)
        return out

    def stat(self, method: str, tasks: list[str], demos: int, variation: str | None = None,
             metric: str = "success") -> Stat:
        """``variation``: an evaluation scene by name; default: the suite's first. ``metric``:
        a key of :data:`METRICS`; a cell without it (stopped at success) counts as missing."""
        episodes, rows = self._episodes(metric), self._rows(method, tasks, demos, variation)
        groups = self.groups(method, tasks, demos, variation, metric)
        n = sum(len(e) for g in groups for e in g)
        per_seed = []
        for seed in sorted(set(rows["seed"])):  # the std over seeds of the task-averaged rate
            s = rows[rows["seed"] == seed]
            rates = [episodes[k].mean() for k in s["key"] if k in episodes]
            if len(rates) == len(tasks):
                per_seed.append(np.mean(rates))
        mean, lo, hi = bootstrap_mean_ci(groups)
        pooled = _pooled(groups)
        if len(groups) == 1 or _flat(groups):
            # one task, or every episode alike (where a bootstrap collapses to a point):
            # a binomial interval, which stays honest at small n
            lo, hi = wilson_interval(int(pooled.sum()), len(pooled))
        return Stat(mean, lo, hi, float(np.std(per_seed)) if len(per_seed) > 1 else 0.0, n, len(per_seed),
                    failed=int((rows["status"] == FAILED).sum()),
                    missing=int((~rows["status"].isin([DONE, FAILED])).sum()
                                + sum(k not in episodes for k in rows.loc[rows["status"] == DONE, "key"])))


def _pooled(groups: list[list[np.ndarray]]) -> np.ndarray:
    """Every episode of nested groups in one array."""
    return np.concatenate([e for g in groups for e in g]) if groups else np.zeros(0)


def _flat(groups: list[list[np.ndarray]]) -> bool:
    """Whether every value of nested groups is the same (a bootstrap of them is a point)."""
    pooled = _pooled(groups)
    return bool(len(pooled)) and pooled.min() == pooled.max()


def _columns(tasks: list[str]) -> dict[str, list[str]]:
    """A table's columns and the tasks behind each: every task, then the paper's averages
    that say something (an average of more than one task; all tasks where both the single-
    and the multi-object kind are present)."""
    cols = {t: [t] for t in tasks}
    groups = {"single-object avg": [t for t in tasks if not multi_object(t)],
              "multi-object avg": [t for t in tasks if multi_object(t)]}
    if len(tasks) > 1:
        cols.update({name: ts for name, ts in groups.items() if ts})
    if all(groups.values()):
        cols["all tasks"] = tasks
    return cols


def main_table(r: Results, demos: int, metric: str = "success") -> pd.DataFrame:
    """Methods x tasks (Tab. I), plus single-/multi-object and overall averages, of one of
    :data:`METRICS`."""
    out = {label: {col: r.stat(label, ts, demos, metric=metric).text(with_std=col in r.tasks)
                   for col, ts in _columns(r.tasks).items()}
           for label in r.methods}
    return pd.DataFrame.from_dict(out, orient="index")


def baseline_delta_table(r: Results, demos: int) -> pd.DataFrame | None:
    """Each default MSG variant minus each single-frame baseline, per task and on the
    averages, with bootstrap intervals: whether MSG is above a baseline, with its error bar."""
    msgs = [label for label, m in r.methods.items() if _default_options(m)]
    baselines = [label for label, m in r.methods.items() if not m.is_msg]
    if not msgs or not baselines:
        return None
    out = {f"{a} vs {b}": {col: _delta_text(r, a, b, ts, demos) for col, ts in _columns(r.tasks).items()}
           for a in msgs for b in baselines}
    return pd.DataFrame.from_dict(out, orient="index")


def _default_options(m: Method) -> bool:
    """An MSG method with every ablation option at its default (a name of its own allowed)."""
    if not m.is_msg:
        return False
    d = Method(composer=m.composer, weighting=m.weighting)
    return all(getattr(m, f) == getattr(d, f) for f in ABLATION_OPTIONS)


def _default_msg(m: Method) -> bool:
    """The unnamed default MSG method of its composer and weighting (Tab. II's cells)."""
    return _default_options(m) and not m.name


def composer_weighting_table(r: Results, demos: int) -> pd.DataFrame | None:
    """Weighting x composer (Tab. II), each averaged over the suite's tasks."""
    ms = [m for m in r.methods.values() if _default_msg(m)]
    composers = list(dict.fromkeys(m.composer for m in ms))
    weightings = list(dict.fromkeys(m.weighting for m in ms))
    if len(composers) * len(weightings) < 2:
        return None
    out = {w: {COMPOSER_RULES[c].title: r.stat(Method(composer=c, weighting=w).label(), r.tasks, demos)
               .text(with_std=False) if Method(composer=c, weighting=w).label() in r.methods else ""
               for c in composers}
           for w in weightings}
    return pd.DataFrame.from_dict(out, orient="index")


def _tab2_grid(r: Results) -> tuple[list[str], list[str]]:
    """The composers (in COMPOSER_RULES order) and weightings (in the suite's) of Tab. II's cells."""
    ms = [m for m in r.methods.values() if _default_msg(m)]
    composers = sorted(dict.fromkeys(m.composer for m in ms), key=list(COMPOSER_RULES).index)
    return composers, list(dict.fromkeys(m.weighting for m in ms))


def _pair_text(r: Results, a: Method, b: Method, demos: int) -> str:
    """a minus b over the suite's tasks (paired), or empty where the suite lacks one of them."""
    la, lb = a.label(), b.label()
    return _delta_text(r, la, lb, r.tasks, demos) if la in r.methods and lb in r.methods else ""


def composer_delta_table(r: Results, demos: int) -> pd.DataFrame | None:
    """Per weighting, each composer minus the one before it (ensemble, flow, flow + MCMC),
    paired on the evaluation scenes over the suite's tasks: whether Tab. II separates its
    composers, not only where their means fall."""
    composers, weightings = _tab2_grid(r)
    pairs = list(zip(composers, composers[1:]))
    if not pairs:
        return None
    title = lambda c: COMPOSER_RULES[c].title  # noqa: E731
    out = {w: {f"{title(b)} vs {title(a)}": _pair_text(r, Method(composer=b, weighting=w),
                                                        Method(composer=a, weighting=w), demos)
               for a, b in pairs}
           for w in weightings}
    return pd.DataFrame.from_dict(out, orient="index")


def weighting_2d_table(r: Results, demos: int) -> pd.DataFrame | None:
    """Per composer, each 2D weighting minus its 6D twin (logvar, particle), paired as above:
    the paper's small, consistent edge of 2D."""
    composers, weightings = _tab2_grid(r)
    twins = [(w, w[:-2] + "6d") for w in weightings if w.endswith("_2d") and w[:-2] + "6d" in weightings]
    if not twins:
        return None
    out = {f"{w2} vs {w6}": {COMPOSER_RULES[c].title: _pair_text(r, Method(composer=c, weighting=w2),
                                                                 Method(composer=c, weighting=w6), demos)
                             for c in composers}
           for w2, w6 in twins}
    return pd.DataFrame.from_dict(out, orient="index")


def ablation_base(m: Method) -> Method | None:
    """The method an ablation is measured against: the same composer and weighting with
    every option at its default, or the composer its rule names (``COMPOSER_RULES``): as in
    the paper's Tab. III, "MCMC-matched steps" is flow with more steps, measured against flow."""
    if not m.is_msg:
        return None
    composer = COMPOSER_RULES[m.composer].ablation_base or m.composer
    base = Method(composer=composer, weighting=m.weighting)
    return None if base.label() == m.model_copy(update={"name": None}).label() else base


def ablation_table(r: Results, demos: int) -> pd.DataFrame | None:
    """Ablation deltas: success minus the base method's, per task, with bootstrap intervals."""
    rows = {}
    for label, m in r.methods.items():
        base = ablation_base(m)
        if base is None or base.label() not in r.methods:
            continue
        rows[f"{label} vs {base.label()}"] = {t: _delta_text(r, label, base.label(), [t], demos) for t in r.tasks}
    return pd.DataFrame.from_dict(rows, orient="index") if rows else None


def _delta(r: Results, a: str, b: str, tasks: list[str], demos: int,
           demos_b: int | None = None, other: Results | None = None) -> tuple[float, float, float] | None:
    """a minus b with a 95% interval: a paired bootstrap over the shared evaluation scenes
    (methods meet the same scenes, so what is hard for one is hard for the other); unpaired
    where the cells do not pair; Newcombe's interval where the differences do not vary.
    ``demos_b``: b's demo count where it is not a's; ``other``: b's results where they are
    another suite's. None: a task of ``tasks`` has no episodes on one side (an average over
    different tasks on the two sides would compare the tasks, not the methods)."""
    nb = demos if demos_b is None else demos_b
    rb = other or r
    if not all(r.groups(a, [t], demos) and rb.groups(b, [t], nb) for t in tasks):
        return None
    ga, gb = r.groups(a, tasks, demos), rb.groups(b, tasks, nb)
    paired = r.paired_differences(a, b, tasks, demos, demos_b=demos_b, other=other)
    delta, lo, hi = bootstrap_mean_ci(paired) if paired else bootstrap_delta_ci(ga, gb)
    pa, pb = _pooled(ga), _pooled(gb)
    if _flat(paired) if paired else (_flat(ga) and _flat(gb)):
        # nothing varies to resample: the bootstrap collapses to a point
        lo, hi = newcombe_interval(int(pa.sum()), len(pa), int(pb.sum()), len(pb))
    return delta, lo, hi


def _delta_text(r: Results, a: str, b: str, tasks: list[str], demos: int, demos_b: int | None = None,
                other: Results | None = None) -> str:
    d = _delta(r, a, b, tasks, demos, demos_b, other)
    return "–" if d is None else _interval_text(d)


def against_table(r: Results, other: Results, demos: int) -> pd.DataFrame | None:
    """Each method's success here minus in ``other`` (another suite: a demo style, a level),
    per task the two share and on the averages, paired on the evaluation scenes where the
    cells pair (the same training seeds and scenes). None: no method and task in common."""
    tasks = [t for t in r.tasks if t in other.tasks]
    labels = [m for m in r.methods if m in other.methods]
    if not tasks or not labels or demos not in other.demo_counts:
        return None
    out = {m: {col: _delta_text(r, m, m, ts, demos, other=other) for col, ts in _columns(tasks).items()}
           for m in labels}
    return pd.DataFrame.from_dict(out, orient="index")


def gap_change(r: Results, other: Results, a: str, b: str, tasks: list[str],
               demos: int) -> tuple[float, float, float] | None:
    """How much more a beats b here than in ``other``: (a - b here) - (a - b there), with a
    bootstrap 95% interval over the evaluation scenes all four cells share (each scene's
    difference of differences resampled within its training seed). None where the cells
    do not pair across the suites."""
    here, there = r.paired_differences(a, b, tasks, demos), other.paired_differences(a, b, tasks, demos)
    same = [r.paired_differences(m, m, tasks, demos, other=other) for m in (a, b)]
    if not here or not there or None in same or [len(g) for g in here] != [len(g) for g in there]:
        return None
    nested = [[x - y for x, y in zip(gh, gt)] for gh, gt in zip(here, there)]
    if _flat(nested):
        # nothing varies to resample (at the ceiling, say), so the bootstrap would give a
        # point: combine the two gaps' own intervals, each honest where it is flat too
        return mover_difference(_delta(r, a, b, tasks, demos), _delta(other, a, b, tasks, demos))
    return bootstrap_mean_ci(nested)


def gap_change_table(r: Results, other: Results, demos: int) -> pd.DataFrame | None:
    """``gap_change`` of each default MSG variant over each single-frame baseline, per
    shared task and on the averages: whether this suite separates MSG from a baseline by
    more than ``other`` does."""
    tasks = [t for t in r.tasks if t in other.tasks]
    common = {k: m for k, m in r.methods.items() if k in other.methods}
    msgs = [k for k, m in common.items() if _default_options(m)]
    baselines = [k for k, m in common.items() if not m.is_msg]
    if not tasks or not msgs or not baselines or demos not in other.demo_counts:
        return None
    rows = {}
    for a in msgs:
        for b in baselines:
            cells = {}
            for col, ts in _columns(tasks).items():
                d = gap_change(r, other, a, b, ts, demos)
                cells[col] = "–" if d is None else _interval_text(d)
            rows[f"{a} vs {b}"] = cells
    return pd.DataFrame.from_dict(rows, orient="index")


def _interval_text(d: tuple[float, float, float]) -> str:
    return f"{d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}]"


def _verdict(d: tuple[float, float, float]) -> str:
    return "above" if d[1] > 0 else "below" if d[2] < 0 else "not separated (the interval holds 0)"


@dataclasses.dataclass
class ScalingClaims:
    """The paper's two data-scaling claims, as measured. ``fewest``/``most``: the suite's
    smallest and largest demo counts; ``against_global``: MSG at ``fewest`` minus the global
    frame at ``most``, per column; ``gap``: MSG minus the object frame at every count, per
    column; ``closing``: per MSG method, how the gap over every task changed from ``fewest``
    to ``most`` (a bootstrap of the two paired gaps); ``lines``: the claims in words."""

    fewest: int
    most: int
    against_global: pd.DataFrame | None
    gap: pd.DataFrame | None
    lines: list[str]


def scaling_claims(r: Results) -> ScalingClaims | None:
    """MSG with the fewest demos against the global frame with the most (the paper: MSG at 5
    demos matches the global frame at its largest count), and whether MSG's gap to the
    object frame closes as the data grows. None without two demo counts and MSG methods."""
    counts = r.demo_counts
    msgs = [label for label, m in r.methods.items() if _default_options(m)]
    glob = next((label for label, m in r.methods.items() if m.baseline == "global"), None)
    obj = next((label for label, m in r.methods.items()
                if m.baseline == "object_frame" and m.frame_source == "sim"), None)
    if len(counts) < 2 or not msgs or (glob is None and obj is None):
        return None
    fewest, most = counts[0], counts[-1]
    cols = _columns(r.tasks)
    everything = r.tasks
    lines: list[str] = []
    against = gap = None
    if glob is not None:
        against = pd.DataFrame.from_dict(
            {f"{a} at {fewest} vs {glob} at {most}": {c: _delta_text(r, a, glob, ts, fewest, most)
                                                     for c, ts in cols.items()} for a in msgs}, orient="index")
        for a in msgs:
            d = _delta(r, a, glob, everything, fewest, most)
            if d is not None:
                lines.append(f"{a} with {fewest} demos minus {glob} with {most}, over every task: "
                             f"{_interval_text(d)}: {_verdict(d)}.")
    if obj is not None:
        rows = {}
        for a in msgs:
            rows[f"{a} vs {obj}"] = {f"{n} demos": _delta_text(r, a, obj, everything, n) for n in counts}
            for task in (r.tasks if len(r.tasks) > 1 else []):
                rows[f"{a} vs {obj} ({task})"] = {f"{n} demos": _delta_text(r, a, obj, [task], n) for n in counts}
            lo_gap, hi_gap = (r.paired_differences(a, obj, everything, n) for n in (fewest, most))
            if lo_gap and hi_gap:
                first, last = _delta(r, a, obj, everything, fewest), _delta(r, a, obj, everything, most)
                flat = _flat(lo_gap) and _flat(hi_gap)  # no spread to resample: as in gap_change
                change = mover_difference(last, first) if flat else bootstrap_delta_ci(hi_gap, lo_gap)
                trend = "it grew" if change[1] > 0 else "it shrank" if change[2] < 0 else "no change separated from 0"
                lines.append(f"{a} minus {obj}, over every task: {_interval_text(first)} with {fewest} demos, "
                             f"{_interval_text(last)} with {most}; the gap changed by {_interval_text(change)} "
                             f"({trend}).")
        gap = pd.DataFrame.from_dict(rows, orient="index")
    return ScalingClaims(fewest, most, against, gap, lines)


def transfer_table(r: Results, task: str, demos: int) -> pd.DataFrame | None:
    """Methods x evaluation scenes for one task (the paper's Fig. S.2 layout)."""
    if len(r.variations) < 2:
        return None
    out = {label: {v: r.stat(label, [task], demos, v).text() for v in r.variations} for label in r.methods}
    return pd.DataFrame.from_dict(out, orient="index")


def frame_error_table(r: Results) -> pd.DataFrame | None:
    """Frame-estimation error of the keypoint methods per task and scene: mean position
    (cm) / rotation (degrees) over every read (fallbacks included: what the policy got),
    the share of reads accepted, and the error of the accepted reads."""
    if not r.frame_errors:
        return None
    t = r.table.set_index("key")
    rows: dict[str, dict[str, str]] = {}
    for key, df in r.frame_errors.items():
        label = f"{t.loc[key, 'task']} ({t.loc[key, 'frame_source']})"
        rows.setdefault(label, {}).setdefault(t.loc[key, "variation"], [])
        rows[label][t.loc[key, "variation"]].append(df)
    out = {}
    for label, by_var in rows.items():
        out[label] = {}
        for v in r.variations:
            if v not in by_var:
                out[label][v] = "–"
                continue
            df = pd.concat(by_var[v])
            text = (f"all reads {df['frame_pos_cm'].mean():.2f} cm / {df['frame_rot_deg'].mean():.1f}°; "
                    f"{df['frame_accepted'].mean():.0%} accepted")
            if "frame_pos_cm_accepted" in df and df["frame_pos_cm_accepted"].notna().any():
                text += (f": {df['frame_pos_cm_accepted'].mean():.2f} cm / "
                         f"{df['frame_rot_deg_accepted'].mean():.1f}°")
            out[label][v] = text + f" (n={len(df)} episodes)"
    return pd.DataFrame.from_dict(out, orient="index")


def scaling_data(r: Results) -> pd.DataFrame:
    """Success vs demo count per (task, method): the data-scaling figure's points."""
    rows = []
    for task in r.tasks:
        for label in r.methods:
            for n in r.demo_counts:
                s = r.stat(label, [task], n)
                if s.episodes:
                    rows.append(dict(task=task, method=label, demos=n, success=s.mean, lo=s.lo, hi=s.hi,
                                     episodes=s.episodes))
    return pd.DataFrame(rows)


def problem_cells(r: Results) -> pd.DataFrame:
    t = r.table[r.table["status"] != DONE]
    err = t["error"].fillna("").map(lambda e: (e.strip().splitlines() or [""])[-1][:160])
    return pd.DataFrame({"task": t["task"], "demos": t["demos"], "seed": t["seed"], "method": t["method"],
                         "status": t["status"], "error": err})


def _commits(df: pd.DataFrame) -> dict[str, int]:
    """Done cells per code state (``abc1234``, ``abc1234+dirty``, ``unknown``), most first."""
    done = df[df["status"] == DONE]
    counts: dict[str, int] = {}
    for commit, dirty in zip(done["commit"], done["dirty"]):
        label = short(commit if isinstance(commit, str) else None, bool(dirty) if dirty is not None else None)
        counts[label] = counts.get(label, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: -kv[1]))


def _n_cells(n: int) -> str:
    return f"{n} cell{'s' if n != 1 else ''}"


def commit_lines(r: Results) -> list[str]:
    """The commits behind the finished cells, with their counts (for the report and the CLI)."""
    counts = _commits(r.table)
    if not counts:
        return ["no finished cells"]
    return [f"commit {label} ({_n_cells(n)})" if label != "unknown"
            else f"unknown commit ({_n_cells(n)}: no git checkout, or written before provenance)"
            for label, n in counts.items()]


def command_lines(r: Results) -> list[str]:
    """The commands that ran the finished cells, with their counts; cells written before
    commands were recorded are counted apart."""
    done = r.table[r.table["status"] == DONE]
    counts = done["command"].fillna("").value_counts(sort=False)
    lines = [f"`{cmd}` ({_n_cells(n)})" for cmd, n in sorted(counts.items()) if cmd]
    if counts.get("", 0):
        lines.append(f"not recorded for {_n_cells(int(counts['']))} (run before commands were recorded)")
    return lines


def provenance_warning(r: Results, demos: int | None = None) -> str | None:
    """A warning for a table whose finished cells come from more than one commit (an
    unknown one counts as one) or from a dirty tree; None when they share one clean state."""
    df = r.table if demos is None else r.table[r.table["demos"] == demos]
    counts = _commits(df)
    commits = {c.removesuffix("+dirty") for c in counts}
    dirty = any(c.endswith("+dirty") for c in counts)
    if len(commits) <= 1 and not dirty:
        return None
    why = []
    if len(commits) > 1:
        why.append(f"from {len(commits)} commits")
    if dirty:
        why.append("from a dirty tree (uncommitted changes)")
    return ("**Mixed provenance**: this table's cells come " + " and ".join(why) + ": "
            + ", ".join(f"{c} x{n}" for c, n in counts.items()) + ".")
