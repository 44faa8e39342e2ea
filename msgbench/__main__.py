"""``python -m msgbench``: the same as the ``msgbench`` command."""

from msgbench.cli import app

app()
