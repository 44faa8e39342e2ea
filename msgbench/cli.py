"""The ``msgbench`` command line. Heavy imports stay inside the commands."""

from __future__ import annotations

from pathlib import Path

import typer

app = typer.Typer(
    help=(
        "msgbench: Multi-Stream Generative policies (MSG), benchmarked in ManiSkill.\n\n"
        "Object-centric flow-matching streams, one per coordinate frame, composed only at "
        "inference (ensemble, flow composition, annealed MCMC)."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.command()
def doctor() -> None:
    """Check this machine: Vulkan for SAPIEN, a ManiSkill env that renders, a local Ray, versions.

    Prints a pass/fail table with the fix for each failure, and exits 1 if any check fails.
    """
    from rich.table import Table

    from msgbench.doctor import run_checks
    from msgbench.term import make_console

    console = make_console()
    with console.status("running checks (about 15 s)..."):
        results = run_checks()
    table = Table(title="msgbench doctor", show_lines=True)
    table.add_column("check")
    table.add_column("result")
    table.add_column("detail / fix", overflow="fold")
    for r in results:
        mark = "[green]PASS[/green]" if r.ok else "[red]FAIL[/red]"
        text = r.detail if r.ok else f"{r.detail}\n[bold]fix:[/bold] {r.fix}"
        table.add_row(r.name, mark, text)
    console.print(table)
    failed = [r for r in results if not r.ok]
    if failed:
        console.print(f"[red]{len(failed)} check(s) failed[/red]")
        raise typer.Exit(1)
    console.print("[green]all checks passed[/green]")


list_app = typer.Typer(help="List what msgbench knows about.", no_args_is_help=True)
app.add_typer(list_app, name="list")


JSON_LIST = typer.Option(False, "--json", help="print JSON (one document) instead of a table")


def _print_json(value) -> None:
    import json

    typer.echo(json.dumps(value, indent=2))


@list_app.command("tasks")
def list_tasks(json_out: bool = JSON_LIST) -> None:
    """The registered tasks: env id, step budget, objects, each skill's stream frames and
    the variation levels (a suite names one as ``PickCube@wide``).

    With --json: a list of {task, env_id, max_steps, objects, skills: [{name, stream_frames}],
    levels: {name: variation options}}.
    """
    from rich.table import Table

    from msgbench.tasks.levels import task_levels
    from msgbench.tasks.registry import all_tasks
    from msgbench.term import make_console

    specs = list(all_tasks().values())
    if json_out:
        _print_json([dict(task=spec.name, env_id=spec.env_id, max_steps=int(spec.max_episode_steps),
                          objects=list(spec.objects),
                          skills=[dict(name=s.name, stream_frames=list(s.stream_frames)) for s in spec.skills],
                          levels=task_levels(spec.name))
                     for spec in specs])
        return
    table = Table(title="msgbench tasks")
    for col in ("task", "env id", "max steps", "objects", "skills (stream frames, source first)", "levels"):
        table.add_column(col, overflow="fold")
    for spec in specs:
        skills = "; ".join(f"{s.name}: {', '.join(s.stream_frames)}" for s in spec.skills)
        table.add_row(spec.name, spec.env_id, str(spec.max_episode_steps), ", ".join(spec.objects), skills,
                      ", ".join(task_levels(spec.name)))
    make_console().print(table)


@app.command()
def demos(
    task: str = typer.Argument(..., help="task name (see `msgbench list tasks`) or ManiSkill env id"),
    n: int = typer.Option(10, "-n", "--num", min=1, help="number of successful demos to keep"),
    seed: int = typer.Option(0, "--seed", min=0, help="first reset seed; failed seeds are skipped"),
) -> None:
    """Record (or reuse from the cache) N successful scripted demos of TASK.

    Stored in ManiSkill's trajectory format (h5 + json) plus msgbench's per-step keys,
    under a content key of (task, expert version, seeds, env kwargs). Prints the folder.
    """
    from rich.progress import Progress

    from msgbench.data.demos import DemoFileError
    from msgbench.tasks.recording import get_demos
    from msgbench.tasks.registry import UnknownTaskError, get_task

    try:
        spec = get_task(task)
    except UnknownTaskError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    with Progress() as bar:
        job = bar.add_task(f"{spec.name} demos", total=n)
        try:
            ds = get_demos(spec, n, seed, progress=lambda done, total: bar.update(job, completed=done))
        except DemoFileError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        bar.update(job, completed=n)
    meta = ds.meta
    typer.echo(f"{len(ds)} demos of {spec.name} (seeds {meta['seeds']}; expert success "
               f"{meta['success_rate']:.0%} of {len(meta['tried'])} tried)")
    typer.echo(str(ds.path))


@app.command()
def train(
    task: str = typer.Argument(..., help="task name (see `msgbench list tasks`)"),
    n: int = typer.Option(10, "-n", "--num", min=1, help="number of demos"),
    seed: int = typer.Option(0, "--seed", min=0, help="first demo seed, and the training seed"),
    streams: str = typer.Option("msg", help="which streams: msg (every skill's frames) or a baseline: "
                                "start_frame, object_frame, acpl, global"),
    steps: int = typer.Option(None, min=1, help="optimiser steps per stream (default: TrainConfig's)"),
) -> None:
    """Train (or reuse from the cache) the streams of TASK on N demos, with a progress bar each.

    Streams are cached by content key, so every composer and baseline that needs a stream
    trains it once. Prints each checkpoint's path.
    """
    import torch
    from rich.progress import Progress

    from msgbench.cache import cache_root
    from msgbench.policy.baselines import BASELINES, baseline_streams, msg_streams
    from msgbench.policy.store import get_stream, stream_path
    from msgbench.policy.stream import StreamConfig
    from msgbench.policy.train import TrainConfig
    from msgbench.tasks.recording import get_demos
    from msgbench.tasks.registry import UnknownTaskError, get_task

    try:
        spec = get_task(task)
    except UnknownTaskError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    if streams == "msg":
        choices = [c for skill in msg_streams(spec) for c in skill]
    elif streams in BASELINES:
        choices = baseline_streams(spec, streams)
    else:
        typer.echo(f"error: --streams must be msg or one of {', '.join(BASELINES)}, got {streams!r}", err=True)
        raise typer.Exit(2)
    from msgbench.data.demos import DemoFileError
    from msgbench.policy.checkpoint_header import CheckpointError

    torch.set_num_threads(1)  # one core per process: two threads were several times slower here
    cfg, train_cfg = StreamConfig(), TrainConfig(**({} if steps is None else {"steps": steps}), seed=seed)
    try:  # every cached demo set and checkpoint is verified against its SHA-256 first
        demos = get_demos(spec, n, seed)
        with Progress() as bar:
            for choice in choices:
                job = bar.add_task(f"skill {choice.skill} {choice.frame}", total=steps)
                _, cached = get_stream(demos, choice, cfg, train_cfg, resume_dir=cache_root() / "training",
                                       progress=lambda done, loss, job=job: bar.update(job, completed=done))
                bar.update(job, completed=steps, description=f"skill {choice.skill} {choice.frame}"
                           + (" (cached)" if cached else ""))
    except (DemoFileError, CheckpointError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    for choice in choices:
        typer.echo(str(stream_path(demos, choice, cfg, train_cfg)))


def _suite_or_exit(arg: str, results, overrides=None, prefer_run: bool = False):
    from msgbench.suite.loader import SuiteError
    from msgbench.suite.resolve import find_suite

    try:
        return find_suite(arg, results, overrides, prefer_run)
    except SuiteError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None


def _csv(values: list[str] | None) -> list[str] | None:
    if not values:
        return None
    return [v for item in values for v in item.split(",") if v]


def _overrides(tasks, seeds, episodes, batch=None, demos=None) -> dict:
    """The command line's quick-subset options, as suite overrides."""
    overrides: dict = {}
    if tasks:
        overrides["tasks"] = _csv(tasks)
    for flag, values in (("seeds", seeds), ("demos", demos)):
        if values:
            try:
                overrides[flag] = [int(v) for v in _csv(values)]
            except ValueError:
                typer.echo(f"error: --{flag} takes integers, got {','.join(values)}", err=True)
                raise typer.Exit(2) from None
    if episodes:
        overrides["eval"] = {"episodes": episodes}
    if batch:
        overrides.setdefault("eval", {})["batch"] = batch
    return overrides


RESULTS_OPTION = typer.Option("results", "--results", help="folder of all suites' results")


def _run_command(suite: str, tasks, seeds, episodes, batch, demos=None) -> str:
    """The command that chose a run's cells, as a user would retype it (recorded in every
    cell, so a report can say which command made its numbers). Where and how fast it ran
    (--workers, --threads, --address, --results) leaves the numbers alone and is not part of it."""
    import shlex

    args = ["msgbench", "run", suite]
    for flag, values in (("--tasks", tasks), ("--demos", demos), ("--seeds", seeds)):
        if values:
            args += [flag, ",".join(_csv(values))]
    for flag, value in (("--episodes", episodes), ("--batch", batch)):
        if value:
            args += [flag, str(value)]
    return shlex.join(args)


@app.command()
def validate(
    suite: str = typer.Argument(..., help="suite file (suites/*.yaml) or suite name"),
    json_out: bool = typer.Option(False, "--json", help='print {"cells", "streams_to_train", "episodes", '
                                  '"estimate_s", "not_measured", "lower_bound", "left_out", "stages_s", '
                                  '"floor_s", "floors_s", "ratios", "floor_not_measured", "evaluation_parts_s", '
                                  '"notes", "core_share", "own_cores_s", "workers", "measured"}'),
    tasks: list[str] = typer.Option(None, "--tasks", help="only these tasks (repeat or comma-separate)"),
    demos: list[str] = typer.Option(None, "--demos", help="only these demo counts"),
    seeds: list[str] = typer.Option(None, "--seeds", help="only these seeds"),
    episodes: int = typer.Option(None, "--episodes", min=1, help="evaluation episodes per cell"),
    batch: int = typer.Option(None, "--batch", min=1, help="episodes run together per worker (eval.batch)"),
    workers: int = typer.Option(None, "--workers", min=1, help="workers the estimate assumes (default: one per core)"),
    measure: bool = typer.Option(False, "--measure", help="first measure every rate the estimate needs that is "
                                 "not measured yet, a few seconds each (simulator and torch), and store it"),
    results: Path = RESULTS_OPTION,
) -> None:
    """Check a suite without running it: print its cell count, the work still to do and
    its estimated wall time on this machine, each stage's floor and their ratio.

    streams_to_train counts the distinct streams not yet in the cache; episodes counts
    the episodes of the cells not yet done. The estimate adds up rates measured by
    earlier runs on this machine (kept in the cache, refreshed by every run); where a
    rate is not measured yet the estimate is a lower bound ("at least"), and says what it
    leaves out. A stage's floor is its bare work at this machine's bare rates: the
    training steps' counted FLOPs at a bare forward+backward's GFLOP/s, the evaluation's
    and the demos' env steps at the raw env's steps/s. With --measure, each missing rate
    is measured first (a few training steps, env steps and policy calls; two demos per
    task) and stored as provisional, so the estimate is whole before the first run.
    Where the jobs that measured the rates got only a share of their cores' time (CPU
    over wall seconds: the machine was shared), a note gives the same work on cores of
    its own. Exits 2 with the file, line and field of the first problems if the suite is malformed.
    """
    import json

    s = _suite_or_exit(suite, results, _overrides(tasks, seeds, episodes, batch, demos))  # before torch is imported
    from msgbench.run.rates import describe
    from msgbench.run.status import work_left

    measured = []
    if measure:
        from msgbench.run.measure import measure_missing

        measured = measure_missing(s, results / s.name, workers=workers,
                                   echo=lambda line: typer.echo(line, err=json_out))
    work = work_left(s, results / s.name, workers=workers)
    est = work["estimate"]
    if json_out:
        out = {k: work[k] for k in ("cells", "streams_to_train", "episodes")}
        out.update(estimate_s=est["seconds"], not_measured=est["missing"], lower_bound=est["lower_bound"],
                   left_out=est["left_out"], stages_s=est["stages"], floor_s=est["floor_s"],
                   floors_s=est["floors"], ratios=est["ratios"], floor_not_measured=est["floor_missing"],
                   evaluation_parts_s=est["evaluation_parts"], notes=est["notes"], core_share=est["core_share"],
                   own_cores_s=est["own_cores_s"], workers=est["workers"], measured=measured)
        typer.echo(json.dumps(out))
        return
    typer.echo(f"suite {s.name}: {work['cells']} cells ({len(s.tasks)} tasks x {len(s.demos)} demo counts x "
               f"{len(s.seeds)} seeds x {len(s.methods)} methods x {len(s.variations)} scenes)")
    typer.echo(f"  streams: {work['streams']} distinct, {work['streams_to_train']} to train "
               f"({work['streams'] - work['streams_to_train']} cached)")
    typer.echo(f"  episodes: {work['episodes']} to run ({work['cells_done']} cells already done)")
    for line in describe(est):
        typer.echo(line)


@app.command()
def run(
    suite: str = typer.Argument(..., help="suite file, e.g. suites/smoke.yaml"),
    workers: int = typer.Option(None, "--workers", min=1, help="local Ray workers (default: one per core)"),
    address: str = typer.Option(None, "--address", help="join this Ray cluster (host:port) instead of a local one"),
    threads: int = typer.Option(None, "--threads", min=1,
                                help="torch threads per worker (default: cores // workers locally, 1 on a cluster)"),
    tasks: list[str] = typer.Option(None, "--tasks", help="only these tasks (repeat or comma-separate)"),
    demos: list[str] = typer.Option(None, "--demos", help="only these demo counts"),
    seeds: list[str] = typer.Option(None, "--seeds", help="only these seeds"),
    episodes: int = typer.Option(None, "--episodes", min=1, help="evaluation episodes per cell"),
    batch: int = typer.Option(None, "--batch", min=1, help="episodes run together per worker (eval.batch; "
                              "results do not depend on it)"),
    results: Path = RESULTS_OPTION,
    progress: bool = typer.Option(True, "--progress/--no-progress",
                                  help="show progress: a live display in a terminal, plain lines otherwise"),
) -> None:
    """Run a suite: record demos, train each stream once, evaluate every method, on Ray.

    Artefacts are cached by content key and written atomically, so a rerun (after Ctrl-C,
    a crash or kill -9) resumes and redoes nothing that finished. Failed tasks are
    retried, then recorded with their traceback, and the suite goes on. Results go to
    results/<suite>/; then `msgbench report <suite>` writes the tables and plots. One run
    at a time writes a results folder: another `msgbench run` into it exits 2 at once,
    naming the run that holds it (a killed run holds nothing).
    """
    import signal

    from msgbench.run.lock import LockHeld, RunLock

    s = _suite_or_exit(suite, results, _overrides(tasks, seeds, episodes, batch, demos))
    command = _run_command(suite, tasks, seeds, episodes, batch, demos)
    try:  # one writer per results folder, from before the first step to the end
        lock = RunLock(results / s.name).acquire(command=command)
    except LockHeld as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    try:
        from msgbench.run.runner import run_plan
        from msgbench.run.status import print_status
        from msgbench.suite.plan import make_plan
        from msgbench.term import make_console

        console = make_console()
        plan = make_plan(s)
        # a shell starts background jobs (`nohup msgbench run ... &`) with SIGINT ignored, and
        # Python keeps it so: honour it anyway, so `kill -INT <pid>` stops a run as Ctrl-C does
        signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            summary = run_plan(plan, results / s.name, workers=workers, address=address, threads=threads,
                               console=console, progress=progress, command=command)
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/yellow]: finished artefacts are kept; rerun the same "
                          "command to resume")
            raise typer.Exit(130) from None
        print_status(plan, results / s.name, console)
        console.print(f"{summary.done} cells run, {summary.skipped} already done, {summary.failed} failed, "
                      f"in {summary.seconds:.0f} s ({summary.workers} workers x {summary.threads} torch threads)")
        console.print(f"next: msgbench report {s.name}")
        if summary.failed:
            raise typer.Exit(1)
    finally:
        lock.release()


@app.command()
def status(
    suite: str = typer.Argument(..., help="suite file or name"),
    tasks: list[str] = typer.Option(None, "--tasks", help="only these tasks (as given to run)"),
    demos: list[str] = typer.Option(None, "--demos", help="only these demo counts (as given to run)"),
    seeds: list[str] = typer.Option(None, "--seeds", help="only these seeds (as given to run)"),
    episodes: int = typer.Option(None, "--episodes", min=1, help="episodes per cell (as given to run)"),
    results: Path = RESULTS_OPTION,
) -> None:
    """Progress of a suite, read from its results files alone (no Ray, no simulator).

    Give the same --tasks/--demos/--seeds/--episodes as to `msgbench run`: episodes are part of
    a cell's key, so a 20-episode run is not progress on a 30-episode suite. Says which
    run, if any, is writing the results now (status never waits for it).
    """
    from msgbench.run.lock import describe, holder
    from msgbench.run.status import print_status
    from msgbench.suite.plan import make_plan
    from msgbench.term import make_console

    s = _suite_or_exit(suite, results, _overrides(tasks, seeds, episodes, demos=demos))
    console = make_console()
    print_status(make_plan(s), results / s.name, console)
    running = holder(results / s.name)
    if running is not None:
        console.print(f"running now: {describe(running)}", markup=False, highlight=False)


@app.command()
def report(
    suite: str = typer.Argument(None, help="suite name or file; default: every suite under --results"),
    results: Path = RESULTS_OPTION,
    out: Path = typer.Option("reports", "--out", help="folder for <suite>.md and <suite>.html"),
    tasks: list[str] = typer.Option(None, "--tasks", help="only these tasks (as given to run)"),
    demos: list[str] = typer.Option(None, "--demos", help="only these demo counts (as given to run)"),
    seeds: list[str] = typer.Option(None, "--seeds", help="only these seeds (as given to run)"),
    episodes: int = typer.Option(None, "--episodes", min=1, help="episodes per cell (as given to run)"),
    against: str = typer.Option(None, "--against", help="another suite's results (name or file, under "
                                "--results) to compare with, method by method"),
    cells: bool = typer.Option(False, "--cells", help="also keep each finished cell's records (spec, metrics, "
                               "episodes; no traces; about 10 kB a cell) in <out>/<suite>_cells/, for "
                               "`msgbench restore`"),
) -> None:
    """Write reports/<suite>.md and a self-contained .html: the paper's tables and plots.

    Success rates with 95% intervals, mean +- std over seeds, composer x weighting,
    ablation deltas and data scaling. Works on a partial run; missing and failed cells
    are marked. Without --tasks/--demos/--seeds/--episodes it reports what the last run of the
    suite ran (its subset included); with them, that subset of the suite file. With
    --against OTHER (for example the same table in another demo style or at another
    level), it adds each method's success minus OTHER's, and each MSG variant's gap over
    each baseline against OTHER's, paired on the evaluation scenes the cells share; the
    subset options choose OTHER's cells too. With
    --cells, the records of the cells behind the tables go beside them, so a committed
    report can be read back into a results folder (`msgbench restore`).
    """
    from msgbench.archive import cells_folder, keep_cells
    from msgbench.checksum import ChecksumError
    from msgbench.policy.checkpoint_header import CheckpointError
    from msgbench.report.build import write_report
    from msgbench.report.tables import Results, commit_lines
    from msgbench.suite.plan import make_plan

    overrides = _overrides(tasks, seeds, episodes, demos=demos)
    if overrides and not suite:
        typer.echo("error: --tasks, --demos, --seeds and --episodes need a suite", err=True)
        raise typer.Exit(2)
    if against and not suite:
        typer.echo("error: --against needs a suite to compare with it", err=True)
        raise typer.Exit(2)
    other = None
    if against:  # the same subset on both sides: OTHER's last run may have been another part of it
        o = _suite_or_exit(against, results, overrides, prefer_run=True)
        if not (results / o.name).is_dir():
            typer.echo(f"error: --against {against}: no results under {results / o.name}; run it first", err=True)
            raise typer.Exit(2)
        other = (o, results / o.name)
    names = [suite] if suite else sorted(p.parent.name for p in results.glob("*/suite.json"))
    if not names:
        typer.echo(f"error: no suite results under {results}/; run `msgbench run SUITE` first", err=True)
        raise typer.Exit(2)
    for name in names:
        s = _suite_or_exit(name, results, overrides, prefer_run=True)  # what was run, with its subset
        try:  # every cell and checkpoint read is verified against its SHA-256
            md, html = write_report(s, results / s.name, out, against=other)
            if cells:
                kept = keep_cells(results / s.name, [c.key for c in make_plan(s).cells], cells_folder(out, s.name))
                typer.echo(f"{cells_folder(out, s.name)}: {kept} finished cells kept")
        except (ChecksumError, CheckpointError) as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        typer.echo(f"{md}\n{html}")
        typer.echo(f"{s.name}: numbers from " + "; ".join(commit_lines(Results(make_plan(s), results / s.name))))


@app.command()
def restore(
    sources: list[Path] = typer.Argument(..., help="report folders (or their <suite>_cells folders) written "
                                         "with `msgbench report --cells`"),
    results: Path = RESULTS_OPTION,
    into: str = typer.Option(None, "--into", help="a suite (name or file): put back only the cells it plans, "
                             "into its results, whichever suite ran them"),
) -> None:
    """Put the finished cells kept beside reports back into the results folder.

    Each kept cell is checked against its SHA256SUMS and copied to
    <results>/<suite>/cells/<key>/, unless a finished copy is there already (a failed or
    damaged one is replaced). The report then reads it like a cell run here, and
    `msgbench run` counts it as done: a suite too long for one machine's lifetime is
    finished in parts, each part's report committed with its cells. A cell run by other
    code versions has another key: the run does it again and the report leaves it out.
    With --into SUITE, a cell that SUITE shares with the suite that ran it (a key is the
    cell's configuration: its streams, options and scenes, not its suite's name) goes into
    SUITE's results too, so it is not run twice; the cell still names the command that ran it.
    Exits 2 naming the file if a kept cell is damaged or a source holds none.
    """
    from msgbench.archive import restore_cells
    from msgbench.checksum import ChecksumError
    from msgbench.suite.plan import make_plan

    target = None
    if into:
        s = _suite_or_exit(into, results)
        target = (s.name, {c.key for c in make_plan(s).cells})
    try:
        done = restore_cells(sources, results, into=target)
    except (ChecksumError, FileNotFoundError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    for suite in sorted(set(done.copied) | set(done.present)):
        typer.echo(f"{results / suite}: {done.copied.get(suite, 0)} cells restored, "
                   f"{done.present.get(suite, 0)} already there")
    if target is not None:
        typer.echo(f"{done.not_planned} kept cells left out: {target[0]} does not plan them")


@list_app.command("methods")
def list_methods(json_out: bool = JSON_LIST) -> None:
    """Baselines, composers and weightings, and the method options of suites.

    With --json: {baselines, composers, weightings: [names], options: {name: default}}.
    """
    from rich.table import Table

    from msgbench.compose.composers import COMPOSERS
    from msgbench.compose.weights import WEIGHTINGS
    from msgbench.policy.baselines import BASELINES
    from msgbench.suite.schema import Method
    from msgbench.term import make_console

    options = {k: f.default for k, f in Method.model_fields.items()
               if k not in ("name", "baseline", "composer", "weighting")}
    if json_out:
        _print_json(dict(baselines=list(BASELINES), composers=list(COMPOSERS), weightings=list(WEIGHTINGS),
                         options=options))
        return
    table = Table(title="msgbench methods")
    table.add_column("kind")
    table.add_column("values", overflow="fold")
    table.add_row("baseline", ", ".join(BASELINES))
    table.add_row("composer", ", ".join(COMPOSERS))
    table.add_row("weighting", ", ".join(WEIGHTINGS))
    # an option whose default depends on the method (None) says so in its description
    table.add_row("options", "; ".join(f"{k} (default {v})" if v is not None
                                       else f"{k} ({Method.model_fields[k].description})" for k, v in options.items()))
    table.add_row("shorthand", "object_frame, msg:flow:exponential, or grid: {composer: [...], weighting: [...]}")
    make_console().print(table)


@list_app.command("suites")
def list_suites(json_out: bool = JSON_LIST) -> None:
    """The suites in suites/, with their cell counts.

    With --json: a list of {file, name, cells, episodes, description, error}; an invalid
    suite has name, cells and episodes null and its error.
    """
    from rich.markup import escape
    from rich.table import Table

    from msgbench.suite.loader import SuiteError, load_suite
    from msgbench.suite.plan import make_plan
    from msgbench.suite.resolve import suite_files
    from msgbench.term import make_console

    rows = []
    for path in suite_files():
        try:
            s = load_suite(path)
            plan = make_plan(s)
            rows.append(dict(file=str(path), name=s.name, cells=len(plan.cells), episodes=int(plan.episodes),
                             description=s.description, error=None))
        except SuiteError as e:
            rows.append(dict(file=str(path), name=None, cells=None, episodes=None, description="", error=str(e)))
    if json_out:
        _print_json(rows)
        return
    table = Table(title="msgbench suites")
    for col in ("file", "name", "cells", "episodes", "description"):
        table.add_column(col, overflow="fold")
    for r in rows:
        if r["error"] is None:
            table.add_row(r["file"], r["name"], str(r["cells"]), str(r["episodes"]), escape(r["description"]))
        else:
            table.add_row(r["file"], "?", "-", "-", f"[red]invalid[/red]: {escape(r['error'])}")
    make_console().print(table)


@app.command()
def version() -> None:
    """Print the msgbench version."""
    import importlib.metadata

    typer.echo(importlib.metadata.version("msgbench"))


def _verify_traces(paths: list[Path]) -> None:
    """Check each trace (and its .rrd) against the SHA256SUMS of the cell that holds it."""
    from msgbench.checksum import verify_member

    for p in paths:
        for f in (p, p.with_suffix(".rrd")):
            if f.is_file():
                verify_member(f, "`msgbench run` with the suite that wrote it records the cell again")


@app.command()
def view(
    path: str = typer.Argument(..., help="an episode (.rrd or its .npz), a cell folder, or a suite's results folder"),
    port: int = typer.Option(8080, "--port", min=0, help="port to serve on (0: any free port)"),
    host: str = typer.Option("127.0.0.1", "--host", help="address to bind; 0.0.0.0 exposes it to the network"),
) -> None:
    """Serve recorded episodes in the browser (viser): scene, trajectories, particles, weights.

    Prints the URL and serves until Ctrl-C.
    """
    import time

    from msgbench.checksum import ChecksumError
    from msgbench.viz.trace import find_traces
    from msgbench.viz.viewer import serve

    try:
        _verify_traces(find_traces(Path(path)))
        viewer = serve(path, host=host, port=port)
    except (FileNotFoundError, ChecksumError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"{len(viewer.episodes)} episode(s): {viewer.url}  (Ctrl-C to stop)")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()


def _reflow(text: str) -> str:
    """Help text from a docstring: each paragraph (paragraphs are separated by blank lines)
    joined into one line, so the help page wraps it to the terminal's width instead of
    keeping the source's line breaks. A paragraph with a list item ("- ", "* ", "1. "), an
    indented line or click's \\b marker is a block and keeps its lines."""
    import inspect
    import re

    out = []
    for paragraph in inspect.cleandoc(text).split("\n\n"):
        lines = paragraph.splitlines()
        block = any(line.startswith("\b") or re.match(r"\s|[-*] |\d+[.)] ", line) for line in lines)
        out.append(paragraph if block else " ".join(line.strip() for line in lines))
    return "\n\n".join(out)


def _reflow_help(*typers: typer.Typer) -> None:
    """Give every command (and group) of these apps its docstring as reflowed help."""
    for t in typers:
        if isinstance(t.info.help, str):
            t.info.help = _reflow(t.info.help)
        for info in t.registered_commands:
            if info.help is None and info.callback is not None and info.callback.__doc__:
                info.help = _reflow(info.callback.__doc__)


_reflow_help(app, list_app)


if __name__ == "__main__":
    app()
