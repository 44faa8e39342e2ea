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


@app.command()
def version() -> None:
    """Print the msgbench version."""
    import importlib.metadata

    typer.echo(importlib.metadata.version("msgbench"))


if __name__ == "__main__":
    app()
