"""Every command's --help fits 80 columns and reflows its paragraphs.

A docstring's hard line breaks must not reach the help page: at 80 columns they left
single words alone on a line ("counts", "names") in the middle of a sentence. A
reflowed paragraph is wrapped greedily, so no line of it could have taken the first
word of the line after it; that is what these tests check, in the help text above the
panels and in the command panels' descriptions.
"""

from __future__ import annotations

import inspect
import re

import click
import pytest
import typer
import typer.main
from typer.testing import CliRunner

from msgbench.cli import app

WIDTH = 80
# a line "could have taken" the next word when it fits with this many columns to spare:
# the help text is printed with one column of padding on each side
SLACK = 2


def _commands(group: click.Group, path: tuple[str, ...] = ()):
    yield path, group
    for name, cmd in sorted(group.commands.items()):
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, (*path, name))
        else:
            yield (*path, name), cmd


COMMANDS = list(_commands(typer.main.get_command(app)))


def _help(path: tuple[str, ...], monkeypatch) -> str:
    import typer.rich_utils as rich_utils

    monkeypatch.setattr(rich_utils, "MAX_WIDTH", WIDTH, raising=False)  # a TERMINAL_WIDTH of the caller's
    result = CliRunner().invoke(app, [*path, "--help"], env={"COLUMNS": str(WIDTH), "TERMINAL_WIDTH": str(WIDTH)},
                                terminal_width=WIDTH)
    assert result.exit_code == 0, result.output
    return result.output


def _body(text: str) -> list[str]:
    """The help text's lines: after the Usage line, before the first panel."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip().startswith("Usage:")) + 1
    end = next((i for i, line in enumerate(lines) if line.startswith("╭")), len(lines))
    return lines[start:end]


def _paragraphs(lines: list[str]) -> list[list[str]]:
    out: list[list[str]] = [[]]
    for line in lines:
        if line.strip():
            out[-1].append(line.rstrip())
        elif out[-1]:
            out.append([])
    return [p for p in out if p]


def hard_breaks(paragraph: list[str], width: int) -> list[str]:
    """Lines of a rendered paragraph that end before they must: the next line's first word
    would have fitted on them. Empty for a greedily wrapped paragraph."""
    bad = []
    for line, following in zip(paragraph, paragraph[1:]):
        word = following.split()[0]
        if len(line.rstrip()) + 1 + len(word) <= width - SLACK:
            bad.append(line.strip())
    return bad


def _panel_entries(text: str, title: str) -> tuple[list[list[str]], int]:
    """The description column of a panel's rows, one list of lines per entry, and its width."""
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("╭") and title in line), None)
    if start is None:
        return [], 0
    end = next(i for i in range(start, len(lines)) if lines[i].startswith("╰"))
    rows = [line[1:-1] for line in lines[start + 1:end]]  # inside the box's sides
    first = rows[0]
    name = re.match(r"\s*\S+\s+", first)
    offset = name.end() if name else 0
    entries: list[list[str]] = []
    for row in rows:
        if row[:offset].strip():
            entries.append([row[offset:]])
        elif entries:
            entries[-1].append(row[offset:])
    return entries, len(first) - offset


def _docstring_paragraphs(cmd: click.Command) -> list[str]:
    doc = getattr(cmd, "callback", None) and cmd.callback.__doc__
    text = inspect.cleandoc(doc) if doc else (cmd.help or "")
    return [" ".join(p.split()) for p in text.split("\n\n") if p.strip()]


def test_the_checker_finds_a_hard_break():
    wrapped = ["streams_to_train counts the distinct streams not yet in the cache; episodes",
               "counts", "the episodes of the cells not yet done."]
    assert hard_breaks(wrapped, WIDTH) == ["counts"]
    assert hard_breaks(["a line that is full enough to take nothing more of the sentence at all, x",
                        "more"], 78) == []


@pytest.mark.parametrize("path", [p for p, _ in COMMANDS], ids=lambda p: " ".join(p) or "msgbench")
def test_help_fits_and_reflows(path, monkeypatch):
    cmd = dict(COMMANDS)[path]
    text = _help(path, monkeypatch)
    too_long = [line for line in text.splitlines() if len(line) > WIDTH]
    assert not too_long, too_long
    body = _body(text)
    for paragraph in _paragraphs(body):
        assert not hard_breaks(paragraph, WIDTH), f"hard line break in {' '.join(path)} --help: {paragraph}"
    flowing = " ".join(" ".join(body).split())
    for paragraph in _docstring_paragraphs(cmd):
        assert paragraph in flowing, f"{' '.join(path)} --help lost: {paragraph!r}"
    entries, column = _panel_entries(text, "Commands")
    for entry in entries:
        assert not hard_breaks(entry, column + 1), f"hard line break in a command's summary: {entry}"


def test_reflow_joins_paragraphs_and_keeps_blocks():
    from msgbench.cli import _reflow

    doc = """First line
        of the summary.

        A paragraph broken
        in the source.

        - a list item
        - another one
        """
    assert _reflow(doc) == ("First line of the summary.\n\nA paragraph broken in the source.\n\n"
                            "- a list item\n- another one")
