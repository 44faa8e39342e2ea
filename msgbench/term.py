"""Output that reads the same in a terminal and through a pipe.

A terminal gets rich's tables and live displays. Anything else (a pipe, a file, a CI
log) gets the same tables without wrapping, so a line holds a whole row and ``grep``
finds it, and no live display (see :mod:`msgbench.run.progress` for the plain lines).
"""

from __future__ import annotations

import sys

# wide enough for any row we print; tables still take only their natural width
PIPE_WIDTH = 10_000


def stdout_is_terminal() -> bool:
    try:
        return sys.stdout.isatty()
    except (AttributeError, ValueError):  # replaced or closed stdout
        return False


def make_console(file=None):
    """A rich Console for stdout (or ``file``): wrapped to the terminal's width in a
    terminal, never wrapped otherwise."""
    from rich.console import Console

    console = Console(file=file)
    if console.is_terminal:
        return console
    return Console(file=file, width=PIPE_WIDTH, soft_wrap=True, no_color=True, highlight=False)
