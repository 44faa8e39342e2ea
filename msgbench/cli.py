"""The ``msgbench`` command line. Heavy imports stay inside the commands."""

from __future__ import annotations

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
    from rich.console import Console
    from rich.table import Table

    from msgbench.doctor import run_checks

    console = Console()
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


@list_app.command("tasks")
def list_tasks() -> None:
    """The registered tasks: env id, step budget, objects and each skill's stream frames."""
    from rich.console import Console
    from rich.table import Table

    from msgbench.tasks.registry import all_tasks

    table = Table(title="msgbench tasks")
    for col in ("task", "env id", "max steps", "objects", "skills (stream frames, source first)"):
        table.add_column(col, overflow="fold")
    for spec in all_tasks().values():
        skills = "; ".join(f"{s.name}: {', '.join(s.frames)}" for s in spec.skills)
        table.add_row(spec.name, spec.env_id, str(spec.max_episode_steps), ", ".join(spec.objects), skills)
    Console().print(table)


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

    from msgbench.data.demos import DemoFileError, get_demos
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
    steps: int = typer.Option(1500, min=1, help="optimiser steps per stream"),
) -> None:
    """Train (or reuse from the cache) the streams of TASK on N demos, with a progress bar each.

    Streams are cached by content key, so every composer and baseline that needs a stream
    trains it once. Prints each checkpoint's path.
    """
    import torch
    from rich.progress import Progress

    from msgbench.data.demos import get_demos
    from msgbench.policy.baselines import BASELINES, baseline_streams, msg_streams
    from msgbench.policy.store import get_stream, stream_path
    from msgbench.policy.stream import StreamConfig
    from msgbench.policy.train import TrainConfig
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
    torch.set_num_threads(1)  # one core per process: two threads were several times slower here
    demos = get_demos(spec, n, seed)
    cfg, train_cfg = StreamConfig(), TrainConfig(steps=steps, seed=seed)
    with Progress() as bar:
        for choice in choices:
            job = bar.add_task(f"skill {choice.skill} {choice.frame}", total=steps)
            _, cached = get_stream(demos, choice, cfg, train_cfg,
                                   progress=lambda done, loss, job=job: bar.update(job, completed=done))
            bar.update(job, completed=steps, description=f"skill {choice.skill} {choice.frame}"
                       + (" (cached)" if cached else ""))
    for choice in choices:
        typer.echo(str(stream_path(demos, choice, cfg, train_cfg)))


@app.command()
def version() -> None:
    """Print the msgbench version."""
    import importlib.metadata

    typer.echo(importlib.metadata.version("msgbench"))


if __name__ == "__main__":
    app()
