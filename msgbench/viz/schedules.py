"""The paper's Fig. 6 for one task: stream weights against skill progress, in four panels.

    plot_weight_schedules(out_png, *, traces, demo_targets=None, title="") -> Path

Args:
    out_png: the PNG to write (matplotlib, Agg).
    traces: weighting name -> episode trace files (``.npz``, or the ``.rrd`` beside one),
        recorded by :func:`msgbench.viz.record.record_episode`. Names starting with
        ``logvar`` fill panel (c), ``particle`` panel (d); schedule names (``exponential``,
        ...) add their recorded weights as dots on panel (a).
    demo_targets: panel (b), skill label -> that skill's log-variance tables (source
        first), each (N, 6) or (N, 2) in world units, row n at progress (n + 1) / N (the
        aligned time steps of ``policy.variance``): the logvar training targets. Read them from
        stream checkpoints with :func:`demo_targets_from_checkpoints`.
    title: the figure title.

Panels: (a) the progress schedules f(p) of ``msgbench.compose.weights``; (b) the variance
weights ``w ∝ exp(-psi)`` of the demo targets; (c) the weights the logvar heads inferred
and (d) the particle-variance weights, both from recorded traces. Each shows the source
stream's weight (targets share the rest): solid for position, dashed for rotation, one
colour per skill; trace panels show every call as a dot and the mean per progress bin as a
line. A panel without data says "no traces" (or "no demo targets").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from safetensors import safe_open

from msgbench.compose.weights import SCHEDULES, schedule
from msgbench.policy.checkpoint_header import read_metadata
from msgbench.viz.trace import GROUPS, EpisodeTrace

PLOTTED_GROUPS = ("position", "rotation")
LINESTYLES = {"position": "-", "rotation": "--"}
N_BINS = 10


def trace_weights(paths: Sequence[Path]) -> pd.DataFrame:
    """The source weight of every call of every trace, long format.

    Returns:
        Columns episode, skill (name), skill_index, call, progress (composed, at the
        weights' element), group (position, rotation, gripper), weight; calls with fewer
        than 2 streams are left out (a lone stream always has weight 1).
    """
    rows = []
    for path in paths:
        t = EpisodeTrace.load(path)
        w, prog = t.group_weights(), t.weight_progress()
        for c in range(len(t.calls)):
            if t.n_streams[c] < 2 or not np.isfinite(prog[c]):
                continue
            for g, group in enumerate(GROUPS):
                k = int(t.call_skill[c])
                rows.append({"episode": str(path), "skill": t.skill_names[k], "skill_index": k, "call": c,
                             "progress": float(prog[c]), "group": group, "weight": float(w[c, 0, g])})
    return pd.DataFrame(rows, columns=["episode", "skill", "skill_index", "call", "progress", "group", "weight"])


def binned_mean(df: pd.DataFrame, n_bins: int = N_BINS) -> pd.DataFrame:
    """Mean weight per (skill, group, progress bin); columns skill, group, progress (bin centre), weight."""
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    centre = pd.cut(df["progress"].clip(0, 1), edges, include_lowest=True, labels=(edges[:-1] + edges[1:]) / 2)
    out = df.assign(bin=centre.astype(float)).groupby(["skill", "group", "bin"], observed=True)["weight"].mean()
    return out.reset_index().rename(columns={"bin": "progress"})


def demo_weights(tables: Sequence[np.ndarray]) -> np.ndarray:
    """Source weights from one skill's demo log-variance tables.

    Args:
        tables: per stream (source first), (N, 6) or (N, 2) world-unit log
            variances of [x, y, z, rx, ry, rz] (or grouped position, rotation).

    Returns:
        (N, 2) the source's position and rotation weight, ``w ∝ exp(-psi)`` over
        streams with psi grouped as the log of the mean variance: frame-invariant, so no
        frame pose is needed.
    """
    grouped = []
    for t in tables:
        t = np.asarray(t, dtype=np.float64)
        if t.shape[-1] == 6:
            var = np.exp(t)
            t = np.log(np.stack([var[:, :3].mean(-1), var[:, 3:].mean(-1)], -1))
        grouped.append(t)
    psi = np.stack(grouped, 0)  # (F, N, 2)
    w = np.exp(-(psi - psi.min(0, keepdims=True)))
    return (w / w.sum(0, keepdims=True))[0]


def demo_targets_from_checkpoints(paths: Sequence[Path], skill_names: Sequence[str] | None = None
                                  ) -> dict[str, list[np.ndarray]]:
    """Each skill's logvar tables read from stream checkpoints (no model is built).

    Args:
        paths: stream checkpoints (``.safetensors``), each skill's in stream order (source first).
        skill_names: labels for skill indices 0, 1, ... (default ``skill<k>``).

    Returns:
        skill label -> list of (N, 6) tables, for ``plot_weight_schedules(demo_targets=...)``.
    """
    by_skill: dict[int, list[np.ndarray]] = {}
    for path in paths:
        k = int(read_metadata(path)["skill"])
        with safe_open(str(path), framework="np") as f:
            by_skill.setdefault(k, []).append(f.get_tensor("variance.logvar"))
    return {(skill_names[k] if skill_names is not None else f"skill{k}"): by_skill[k] for k in sorted(by_skill)}


def _colours(dfs: Sequence[pd.DataFrame], demo_targets) -> dict[str, tuple]:
    """One colour per skill across panels: by skill index in traces, else by demo-target order."""
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    index = {}
    for df in dfs:
        index.update(zip(df["skill"], df["skill_index"]))
    for i, name in enumerate(demo_targets or {}):
        index.setdefault(name, i)
    return {name: cmap(int(i) % 10) for name, i in index.items()}


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4", fontsize=12)


def _style(ax, letter: str, caption: str) -> None:
    ax.set_title(f"({letter}) {caption}", fontsize=10)
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("skill progress p")
    ax.grid(alpha=0.3)


def _trace_panel(ax, df: pd.DataFrame, colours: dict[str, tuple]) -> None:
    if df.empty:
        _empty(ax, "no traces")
        return
    markers = dict(zip(df["weighting"].unique(), "osD^v" * 4))
    for (name, skill, group), part in df[df["group"].isin(PLOTTED_GROUPS)].groupby(["weighting", "skill", "group"]):
        ax.scatter(part["progress"], part["weight"], s=8, alpha=0.35, color=colours[skill], marker=markers[name])
        mean = binned_mean(part)
        ax.plot(mean["progress"], mean["weight"], LINESTYLES[group], color=colours[skill],
                label=f"{name} {skill} {group[:3]}")
    ax.legend(fontsize=6, loc="best")


def plot_weight_schedules(out_png: Path, *, traces: Mapping[str, Sequence[Path]],
                          demo_targets: Mapping[str, Sequence[np.ndarray]] | None = None,
                          title: str = "") -> Path:
    """Write the four-panel weight figure; see the module docstring for the arguments."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    dfs = {n: trace_weights(v).assign(weighting=n) for n, v in traces.items() if v}
    colours = _colours(list(dfs.values()), demo_targets)
    fig, axes = plt.subplots(1, 4, figsize=(16, 4), sharey=True)
    p = torch.linspace(0, 1, 201, dtype=torch.float64)
    ax = axes[0]
    for name in SCHEDULES:
        ax.plot(p.numpy(), schedule(name, p, 2)[:, 0, 0].numpy(), label=name)
    for name in (n for n in dfs if n in SCHEDULES):
        df = dfs[name][dfs[name]["group"] == "position"]
        ax.scatter(df["progress"], df["weight"], s=8, alpha=0.5, label=f"{name} (recorded)")
    ax.set_ylabel("source stream weight $w_1$")
    ax.legend(fontsize=7)
    _style(ax, "a", "progress schedules")

    ax = axes[1]
    if demo_targets:
        for skill, tables in demo_targets.items():
            if len(tables) < 2:
                continue
            w = demo_weights(tables)
            n = w.shape[0]
            x = (np.arange(n) + 1) / n  # row n of a logvar table sits at progress (n + 1) / N (policy.variance)
            for g, group in enumerate(PLOTTED_GROUPS):
                ax.plot(x, w[:, g], LINESTYLES[group], color=colours[skill], marker=".", label=f"{skill} {group[:3]}")
        ax.legend(fontsize=7)
    else:
        _empty(ax, "no demo targets")
    _style(ax, "b", "variance-based (demo data)")

    for ax, prefix in ((axes[2], "logvar"), (axes[3], "particle")):
        picked = [df for n, df in dfs.items() if n.startswith(prefix)]
        _trace_panel(ax, pd.concat(picked) if picked else pd.DataFrame(), colours)
    _style(axes[2], "c", "variance-based (inferred)")
    _style(axes[3], "d", "particle-variance-based")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
