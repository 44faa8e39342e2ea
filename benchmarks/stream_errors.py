"""Per-stream chunk error against skill progress, for a suite's trained streams (a diagnostic, not a test).

    python benchmarks/stream_errors.py suites/main.yaml --tasks PegInsertionSide [--seeds 0 1 2] \\
        [--bins 5] [--held-out 5] [--out stream_errors.json]

Where MSG falls below a single-frame baseline, this says which stream is off, and when.
For every stream a cell of the suite uses (MSG's source and target streams, each
baseline's), it samples one chunk per step of held-out demos (recorded from seed 7_000,
never the demo or evaluation seeds) with the policy's Euler steps, and prints the mean
position error (mm) of the chunk in progress bins of its skill, beside the weight the
progress schedule of the suite's MSG methods gives that stream there. A stream is read
from the cache the run filled: nothing is trained here.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from msgbench.compose.weights import SCHEDULES, schedule
from msgbench.data.demos import HELD_OUT_SEED
from msgbench.policy.chunk_error import chunk_errors
from msgbench.policy.flow import STEPS
from msgbench.policy.store import load_stream
from msgbench.run.stages import EVAL_DTYPE, n_samples
from msgbench.suite.loader import load_suite
from msgbench.suite.plan import make_plan, task_spec
from msgbench.tasks.recording import get_demos


def _roles(plan) -> dict[str, dict]:
    """Every stream job of the plan, with the methods that use it and its place in the skill."""
    out: dict[str, dict] = {}
    for cell in plan.cells:
        for skill_jobs in cell.streams:
            for index, job in enumerate(skill_jobs):
                r = out.setdefault(job.id, dict(job=job, cell=cell, index=index, n=len(skill_jobs), methods=[]))
                if cell.method.name not in r["methods"]:
                    r["methods"].append(cell.method.name)
                if cell.method.is_msg:
                    r["weighting"], r["index"], r["n"] = cell.method.weighting, index, len(skill_jobs)
    return out


def measure(plan, bins: int, held_out_n: int) -> list[dict]:
    edges = torch.linspace(0, 1, bins + 1, dtype=torch.float64)
    centres = (edges[:-1] + edges[1:]) / 2
    rows, held_out, train_demos = [], {}, {}
    for r in _roles(plan).values():
        job, cell = r["job"], r["cell"]
        spec = task_spec(cell.task)
        if job.demos.key not in train_demos:
            train_demos[job.demos.key] = get_demos(spec, job.demos.n, job.demos.seed)
        demos = train_demos[job.demos.key]
        path = job.path(n_samples(job, demos))
        if not path.exists():
            raise SystemExit(f"error: stream {job.choice} of {spec.name} seed {job.train.seed} is not in the "
                             f"cache ({path}); run `msgbench run` on the suite first")
        if spec.name not in held_out:
            held_out[spec.name] = get_demos(spec, held_out_n, HELD_OUT_SEED)
        model = load_stream(path).to(EVAL_DTYPE)
        e = chunk_errors(model, held_out[spec.name].demos, job.choice.skill, steps=STEPS)
        which = torch.bucketize(e.progress.clamp(0, 1 - 1e-9), edges[1:-1], right=True)
        per_bin = [1000 * float(e.pos[which == b].mean()) if (which == b).any() else math.nan for b in range(bins)]
        weight = None
        if r.get("weighting") in SCHEDULES:
            weight = schedule(r["weighting"], centres, r["n"])[:, r["index"], 0].tolist()
        rows.append(dict(task=spec.name, seed=job.train.seed, skill=spec.skills[job.choice.skill].name,
                         frame=job.choice.frame, context=list(job.choice.context), methods=r["methods"],
                         samples=len(e), pos_mm=1000 * float(e.pos.mean()),
                         rot_deg=math.degrees(float(e.rot.mean())), pos_mm_by_progress=per_bin,
                         schedule_weight=weight, bins=bins))
    return rows


def markdown(rows: list[dict]) -> str:
    bins = rows[0]["bins"]
    head = " | ".join(f"p {b / bins:.1f}-{(b + 1) / bins:.1f}" for b in range(bins))
    lines = [f"| task | seed | skill | stream | used by | mm (all) | deg (all) | {head} |",
             "|" + "---|" * (7 + bins)]
    for r in sorted(rows, key=lambda r: (r["task"], r["seed"], r["skill"], r["frame"])):
        cells = []
        for b, mm in enumerate(r["pos_mm_by_progress"]):
            w = f" (w {r['schedule_weight'][b]:.2f})" if r["schedule_weight"] else ""
            cells.append(f"{mm:.1f}{w}")
        frame = r["frame"] + (f" [{', '.join(r['context'])}]" if r["context"] else "")
        lines.append(f"| {r['task']} | {r['seed']} | {r['skill']} | {frame} | {', '.join(r['methods'])} | "
                     f"{r['pos_mm']:.1f} | {r['rot_deg']:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("suite", type=Path)
    parser.add_argument("--tasks", nargs="+", required=True)
    parser.add_argument("--seeds", nargs="+", type=int, help="training seeds (default: the suite's)")
    parser.add_argument("--bins", type=int, default=5, help="progress bins of each skill")
    parser.add_argument("--held-out", type=int, default=5, help="held-out demos (seeds from 7000)")
    parser.add_argument("--out", type=Path, help="also write the rows as JSON here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    overrides = {"tasks": args.tasks, **({"seeds": args.seeds} if args.seeds else {})}
    rows = measure(make_plan(load_suite(args.suite, overrides)), args.bins, args.held_out)
    print(markdown(rows))
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
