"""``msgbench report``: a suite's results as Markdown and a self-contained HTML page.

The Markdown links its PNG plots (written beside it); the HTML embeds them, so it can
be mailed or opened anywhere.
"""

from __future__ import annotations

import base64
import datetime
import html
from pathlib import Path

import pandas as pd

from msgbench.report import plots
from msgbench.report.tables import (
    Results,
    ablation_table,
    against_table,
    baseline_delta_table,
    command_lines,
    commit_lines,
    composer_delta_table,
    composer_weighting_table,
    frame_error_table,
    gap_change_table,
    main_table,
    problem_cells,
    provenance_warning,
    scaling_claims,
    scaling_data,
    transfer_table,
    weighting_2d_table,
)
from msgbench.results import retry_counts
from msgbench.suite.plan import make_plan
from msgbench.suite.schema import Suite
from msgbench.tasks.registry import get_task


def markdown_table(df: pd.DataFrame, index: str = "") -> str:
    cols = [index, *map(str, df.columns)]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for idx, row in df.iterrows():
        lines.append("| " + " | ".join([str(idx), *(str(v) for v in row)]) + " |")
    return "\n".join(lines)


def _budget(s: Suite) -> str:
    t = s.train
    if t.epochs is not None:
        budget = (f"{t.epochs:g} epochs per stream over its own samples, the same for every demo count "
                  f"(batch {t.batch})")
    else:
        budget = f"{t.steps} optimiser steps per stream (batch {t.batch}), the same for every demo count"
    if t.early_stop is not None:
        e = t.early_stop
        budget += (f", at most: a stream stops once its chunk error on {e.held_out} held-out demos has not "
                   f"improved for {e.patience} steps (checked every {e.check_every}), keeping the best checked "
                   "weights")
    return budget


Section = tuple[str, str, list[Path]]  # title, markdown body, figures


def _style(s: Suite) -> str:
    """The suite's demo style, naming the tasks whose experts move the same in every style."""
    same = [t.name for t in s.tasks if s.demo_style not in get_task(t.name).demo_styles]
    return f"{s.demo_style} style" + (f"; {', '.join(dict.fromkeys(same))}: the planner's demos, no grasped "
                                      "object to lift" if same else "")


def _run_section(s: Suite, r: Results) -> Section:
    """What ran: cells, tasks, seeds, budget, the success convention, code and commands."""
    st = r.table["status"].value_counts().to_dict()
    n_ep = int(sum(len(e) for e in r.episodes.values()))
    split = "evaluation seeds from 10000" if s.eval.split == "test" else "validation seeds from 5000"
    intro = (f"{s.description}\n\n" if s.description else "") + (
        f"- cells: {len(r.table)} ({st.get('done', 0)} done, {st.get('failed', 0)} failed, "
        f"{st.get('missing', 0)} missing); {n_ep} episodes in all\n"
        f"- tasks: {', '.join(r.tasks)}; demos: {', '.join(map(str, r.demo_counts))} ({_style(s)}); "
        f"seeds: {', '.join(map(str, s.seeds))}; {s.eval.episodes} episodes per cell ({split})\n"
        f"- training: {_budget(s)}\n"
        "- success is ManiSkill's own `info[\"success\"]` at any step of the episode (success once; "
        + ("episodes end at their first success, so success at the end is not measured). " if s.eval.stop_on_success
           else "episodes run to the task's step budget, and success at the end has its own table). ")
        + "Each entry: mean [95% interval] "
        "(n = episodes behind it): Wilson for one task, bootstrap (episodes resampled within seeds) for "
        "averages over tasks (Wilson where every episode agrees) and for deltas; ± is the std over seeds "
        "where there are several. "
        "`*` marks an entry with failed or missing cells, `–` one with no finished cell.")
    intro += "\n- code: " + "; ".join(commit_lines(r))
    commands = command_lines(r)
    if commands:
        intro += "\n- run by: " + "; ".join(commands)
    retries = retry_counts(r.suite_dir)
    if retries:
        intro += (f"\n- retries: {sum(retries.values())} tasks retried ("
                  + ", ".join(f"{n} {k}" for k, n in sorted(retries.items())) + "; errors in events.jsonl)")
    return "Run", intro, []


def _methods_sections(r: Results, n: int, figdir: Path) -> list[Section]:
    """Tab. I at ``n`` demos: methods x tasks, with its plot."""
    body = markdown_table(main_table(r, n), "method")
    warning = provenance_warning(r, n)
    if warning:
        body = warning + "\n\n" + body
    return [(f"Methods x tasks ({n} demos)", body, [plots.success_bars(r, n, figdir / f"success_{n}.png")])]


def _at_end_sections(r: Results, n: int) -> list[Section]:
    if not r.at_end:
        return []
    return [(f"Success at the end ({n} demos)",
             "ManiSkill's other convention: `info[\"success\"]` at the episode's last step, the episode "
             "run to its step budget whatever happened before. The table above counts success at any "
             "step (success once), the headline.\n\n"
             + markdown_table(main_table(r, n, metric="success_at_end"), "method"), [])]


def _baseline_delta_sections(r: Results, n: int) -> list[Section]:
    deltas = baseline_delta_table(r, n)
    if deltas is None:
        return []
    return [(f"MSG against the baselines ({n} demos)",
             "Each MSG variant's success (once) minus each single-frame baseline's, with a bootstrap "
             "95% interval of the difference: paired on the evaluation scenes the two share "
             "(each scene's outcome difference resampled within its training seed), unpaired "
             "where the cells do not pair. An interval above 0 says MSG is above that baseline "
             "there.\n\n" + markdown_table(deltas, "MSG vs baseline"), [])]


def _composer_weighting_sections(r: Results, n: int) -> list[Section]:
    cw = composer_weighting_table(r, n)
    if cw is None:
        return []
    out = [(f"Composer x weighting ({n} demos, mean over tasks)", markdown_table(cw, "weighting"), [])]
    tables = [markdown_table(t, "weighting") for t in (composer_delta_table(r, n), weighting_2d_table(r, n))
              if t is not None]
    if tables:
        out.append((f"Composer x weighting: paired differences ({n} demos)",
                    "Success of one variant minus another's, paired on the evaluation scenes, over the suite's "
                    "tasks, with a bootstrap 95% interval: each composer against the one before it under the "
                    "same weighting, and each 2D weighting against its 6D twin under the same composer.\n\n"
                    + "\n\n".join(tables), []))
    return out


def _ablation_sections(r: Results, n: int) -> list[Section]:
    ab = ablation_table(r, n)
    if ab is None:
        return []
    return [(f"Ablation deltas ({n} demos)",
             "Success minus the base method's (same composer and weighting, default options), "
             "with a bootstrap 95% interval of the difference.\n\n" + markdown_table(ab, "ablation"), [])]


def _transfer_sections(r: Results) -> list[Section]:
    if len(r.variations) < 2:
        return []
    return [(f"Transfer: {task} ({n} demos)",
             "Success per evaluation scene (the demos and the keypoint references are taken "
             f"in the '{r.variations[0]}' scene).\n\n" + markdown_table(transfer_table(r, task, n), "method"), [])
            for n in r.demo_counts for task in r.tasks]


def _frame_error_sections(s: Suite, r: Results) -> list[Section]:
    fe = frame_error_table(r)
    if fe is None:
        return []
    return [("Frame estimation error", "Keypoint frames against the simulator's ground truth at every "
             f"read, rotation up to the symmetry {s.perception.symmetry}.\n\n"
             + markdown_table(fe, "task (backbone)"), [])]


def _scaling_sections(s: Suite, r: Results, figdir: Path) -> list[Section]:
    if len(r.demo_counts) < 2:
        return []
    fig = plots.scaling(scaling_data(r), figdir / "scaling.png", _budget(s))
    out = [("Data scaling", f"Success vs number of demos (95% Wilson intervals); training budget: {_budget(s)}.",
            [fig])]
    claims = scaling_claims(r)
    if claims is None:
        return out
    text = ["Each difference has a bootstrap 95% interval, paired on the evaluation scenes the two "
            "cells share (same training seed); an interval above 0 says the first is above the second."]
    text += ["", *[f"- {line}" for line in claims.lines]]
    if claims.against_global is not None:
        text += ["", f"MSG with {claims.fewest} demos minus the global frame with {claims.most}:", "",
                 markdown_table(claims.against_global, "MSG vs global frame")]
    if claims.gap is not None:
        text += ["", "MSG minus the object frame at every demo count:", "",
                 markdown_table(claims.gap, "MSG vs object frame")]
    return out + [("Data scaling: the paper's two claims", "\n".join(text), [])]


def _weight_sections(r: Results, figdir: Path) -> list[Section]:
    weights = plots.weight_schedules(r, figdir)
    if not weights:
        return []
    return [("Stream weights vs progress",
             "The paper's Fig. 6 panels per task: (a) progress schedules, (b) variance weights from the "
             "demos (the logvar training targets), (c) weights the logvar models infer, (d) particle-"
             "variance weights, from the recorded traces.", weights)]


def _problem_sections(r: Results) -> list[Section]:
    bad = problem_cells(r)
    return [("Failed and missing cells", markdown_table(bad.set_index("task"), "task"), [])] if len(bad) else []


def _against_sections(s: Suite, r: Results, other: tuple[Suite, Results] | None) -> list[Section]:
    """This suite against another (a demo style, a level): each method's change, and each
    MSG variant's gap over each baseline here against there."""
    if other is None:
        return []
    o, ro = other
    out = []
    for n in r.demo_counts:
        deltas, gaps = against_table(r, ro, n), gap_change_table(r, ro, n)
        if deltas is None:
            continue
        body = [f"Success here (`{s.name}`: {_style(s)}) minus in `{o.name}` ({_style(o)}), for the methods "
                f"and tasks the two share (`{o.name}`'s cells: {'; '.join(commit_lines(ro))}). A bootstrap 95% "
                "interval, paired on the evaluation scenes where the two cells share them (the same training "
                "seed and scenes), unpaired otherwise.", "", markdown_table(deltas, "method")]
        if gaps is not None:
            body += ["", "Whether this suite separates MSG from a baseline by more than the other: (MSG minus "
                     "the baseline here) minus (the same there), per scene, with a bootstrap 95% interval "
                     "(the two gaps' intervals combined where no scene varies; – where the four cells "
                     "do not share their scenes).", "", markdown_table(gaps, "gap")]
        out.append((f"Against {o.name} ({n} demos)", "\n".join(body), []))
    return out


def _sections(s: Suite, r: Results, figdir: Path, other: tuple[Suite, Results] | None = None) -> list[Section]:
    """The report's sections, in order; a section with nothing to show is left out."""
    out = [_run_section(s, r)]
    for n in r.demo_counts:
        out += (_methods_sections(r, n, figdir) + _at_end_sections(r, n) + _baseline_delta_sections(r, n)
                + _composer_weighting_sections(r, n) + _ablation_sections(r, n))
    return (out + _against_sections(s, r, other) + _transfer_sections(r) + _frame_error_sections(s, r)
            + _scaling_sections(s, r, figdir) + _weight_sections(r, figdir) + _problem_sections(r))


def write_report(suite: Suite, suite_dir: Path, out_dir: Path,
                 against: tuple[Suite, Path] | None = None) -> tuple[Path, Path]:
    """Write ``<out_dir>/<suite>.md`` (plots in ``<suite>_files/``) and ``<suite>.html``.
    ``against``: another suite and its results folder, compared method by method."""
    out_dir = Path(out_dir)
    figdir = out_dir / f"{suite.name}_files"
    figdir.mkdir(parents=True, exist_ok=True)
    r = Results(make_plan(suite), suite_dir)
    other = None if against is None else (against[0], Results(make_plan(against[0]), against[1]))
    sections = _sections(suite, r, figdir, other)
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    md = [f"# msgbench report: {suite.name}", f"_generated {stamp} from {suite_dir}_"]
    page = [f"<h1>msgbench report: {html.escape(suite.name)}</h1>",
            f"<p><em>generated {stamp} from {html.escape(str(suite_dir))}</em></p>"]
    for title, body, figs in sections:
        md += [f"## {title}", body] + [f"![{f.stem}]({figdir.name}/{f.name})" for f in figs if f]
        page += [f"<h2>{html.escape(title)}</h2>", _html_body(body)]
        for f in figs:
            if f:
                data = base64.b64encode(f.read_bytes()).decode()
                page.append(f'<img alt="{f.stem}" src="data:image/png;base64,{data}" style="max-width:100%">')
    md_path, html_path = out_dir / f"{suite.name}.md", out_dir / f"{suite.name}.html"
    md_path.write_text("\n\n".join(md) + "\n")
    style = ("body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:3px 6px}"
             "th{background:#f3f3f3}")
    html_path.write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(suite.name)}"
                         f"</title><style>{style}</style></head><body>{''.join(page)}</body></html>\n")
    return md_path, html_path


def _html_body(md: str) -> str:
    """Our Markdown subset (tables, bullets, paragraphs) as HTML."""
    out, rows, bullets = [], [], []

    def flush():
        if rows:
            head, *body = rows
            cells = lambda r, t: "".join(f"<{t}>{html.escape(c.strip())}</{t}>" for c in r)  # noqa: E731
            out.append("<table><tr>" + cells(head, "th") + "</tr>"
                       + "".join("<tr>" + cells(r, "td") + "</tr>" for r in body) + "</table>")
            rows.clear()
        if bullets:
            out.append("<ul>" + "".join(f"<li>{html.escape(b)}</li>" for b in bullets) + "</ul>")
            bullets.clear()

    for line in md.splitlines():
        if line.startswith("|"):
            if not set(line) <= set("|-: "):
                rows.append(line.strip("|").split("|"))
        elif line.startswith("- "):
            bullets.append(line[2:])
        else:
            flush()
            if line.strip():
                out.append(f"<p>{html.escape(line)}</p>")
    flush()
    return "".join(out)
