"""The report's figures (matplotlib, Agg): success bars, data scaling, stream weights."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from msgbench.results import cell_dir
from msgbench.tasks.levels import LEVEL_SEP
from msgbench.tasks.registry import get_task
from msgbench.viz.schedules import demo_targets_from_checkpoints, plot_weight_schedules
from msgbench.viz.trace import find_traces


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def success_bars(r, demos: int, path: Path) -> Path | None:
    """Success per method and task, with bootstrap 95% intervals."""
    import numpy as np

    plt = _plt()
    tasks, methods = r.tasks, list(r.methods)
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(tasks) * max(1, len(methods) / 4)), 3.8))
    width = 0.8 / max(1, len(methods))
    for i, label in enumerate(methods):
        stats = [r.stat(label, [t], demos) for t in tasks]
        x = np.arange(len(tasks)) + i * width
        mean = [s.mean if s.episodes else 0.0 for s in stats]
        err = [[max(0.0, s.mean - s.lo) if s.episodes else 0 for s in stats],
               [max(0.0, s.hi - s.mean) if s.episodes else 0 for s in stats]]
        ax.bar(x, mean, width, yerr=err, capsize=2, label=label)
    ax.set_xticks(np.arange(len(tasks)) + 0.4 - width / 2, tasks)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success")
    ax.set_title(f"success, {demos} demos (bootstrap 95% intervals)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def scaling(df: pd.DataFrame, path: Path, budget: str) -> Path | None:
    """The data-scaling figure (the paper's Fig. 7): success vs demos, per task. Methods are
    dodged a little along the (log) demo axis, so equal points do not hide each other."""
    import textwrap

    from matplotlib.ticker import NullFormatter

    if df.empty:
        return None
    plt = _plt()
    tasks, methods = list(dict.fromkeys(df["task"])), list(dict.fromkeys(df["method"]))
    counts = sorted(set(df["demos"]))
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for label, g in df[df["task"] == task].groupby("method", sort=False):
            dodge = 1.04 ** (methods.index(label) - (len(methods) - 1) / 2)
            ax.errorbar(g["demos"] * dodge, g["success"], yerr=[g["success"] - g["lo"], g["hi"] - g["success"]],
                        marker="o", capsize=3, label=label)
        ax.set_xscale("log")
        ax.set_xticks(counts, [str(n) for n in counts])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_ylim(0, 1.05)
        ax.set_xlabel("demos")
        ax.set_title(task)
    axes[0][0].set_ylabel("success (95% Wilson intervals)")
    axes[0][-1].legend(fontsize=7)
    fig.suptitle(textwrap.fill(f"data scaling; {budget}", width=int(60 * len(tasks))), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def weight_schedules(r, figdir: Path) -> list[Path]:
    """One four-panel weight figure per task that has recorded MSG traces."""
    figs = []
    for task in r.tasks:
        traces: dict[str, list[Path]] = {}
        checkpoints: list[Path] = []
        for cell in r.plan.cells:
            if cell.task.label != task or not cell.method.is_msg:
                continue
            folder = cell_dir(r.suite_dir, cell.key) / "traces"
            found = find_traces(folder) if folder.is_dir() else []
            if found:
                traces.setdefault(cell.method.weighting, []).extend(found)
            if not checkpoints:
                paths = [j.path() for skill in cell.streams for j in skill if j.epochs is None]
                if paths and all(p.is_file() for p in paths):
                    checkpoints = paths
        if not traces:
            continue
        names = [s.name for s in get_task(task.partition(LEVEL_SEP)[0]).skills]
        targets = demo_targets_from_checkpoints(checkpoints, names) if checkpoints else None
        figs.append(plot_weight_schedules(figdir / f"weights_{task}.png", traces=traces, demo_targets=targets,
                                          title=f"{task}: stream weights vs progress"))
    return figs
