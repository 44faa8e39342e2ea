"""Load a suite file: YAML -> ``extends:`` merge -> shorthands and grids expanded -> pydantic.

Every error is a :class:`SuiteError` whose message names the file, the line where the
YAML has one, the field, and what is allowed.
"""

from __future__ import annotations

import difflib
import itertools
import math
import re
import types
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml
from pydantic import ValidationError

from msgbench.tasks.levels import DEFAULT as DEFAULT_LEVEL
from msgbench.tasks.levels import LEVEL_SEP

if TYPE_CHECKING:
    from msgbench.suite.schema import Method, Suite

Loc = tuple[Any, ...]
GRID_KEY = "grid"
MAX_BYTES = 1 << 20  # a suite is a page of YAML; anything larger is not one
# Bounds on the YAML tree, checked before it is built: the suites in suites/ have at most
# 121 values and 6 levels, so these leave a wide margin and still stop an alias bomb at once.
MAX_NODES = 50_000
MAX_DEPTH = 32
MAX_METHODS = 1000  # after grids are expanded; the largest shipped suite has a few dozen


def _schema():
    """The suite schema, imported once the YAML is read and bounded: it imports torch
    (seconds), and a malformed file is refused without that cost."""
    from msgbench.suite import schema

    return schema


class SuiteError(ValueError):
    """A suite that cannot be used; the message says where and why."""


def _lines(node: yaml.Node, loc: Loc = (), out: dict[Loc, int] | None = None) -> dict[Loc, int]:
    """Map each key path of a composed YAML tree to its 1-based line."""
    out = {} if out is None else out
    out.setdefault(loc, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            key = (*loc, k.value)
            out[key] = k.start_mark.line + 1
            _lines(v, key, out)
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            _lines(v, (*loc, i), out)
    return out


def _field(loc: Loc) -> str:
    return ".".join(str(p) if not isinstance(p, int) else f"[{p}]" for p in loc).replace(".[", "[")


def _text(path: Path) -> str:
    """The file's text; a SuiteError for anything that is not a readable UTF-8 file of at most 1 MB."""
    try:
        if path.is_dir():
            raise SuiteError(f"{path}: is a folder, not a suite file (give a .yaml file in it)")
        size = path.stat().st_size
        if size > MAX_BYTES:
            raise SuiteError(f"{path}: {size} bytes; a suite file is at most {MAX_BYTES} bytes (1 MB)")
        blob = path.read_bytes()
    except FileNotFoundError:
        raise SuiteError(f"{path}: no such suite file") from None
    except OSError as e:
        raise SuiteError(f"{path}: cannot be read ({e.strerror or e})") from None
    if len(blob) > MAX_BYTES:  # grew since stat
        raise SuiteError(f"{path}: over {MAX_BYTES} bytes; a suite file is at most 1 MB")
    try:
        return blob.decode("utf-8")
    except UnicodeDecodeError as e:
        line = blob.count(b"\n", 0, e.start) + 1
        col = e.start - (blob.rfind(b"\n", 0, e.start) + 1) + 1
        raise SuiteError(f"{path}:{line}: not UTF-8 text (byte 0x{blob[e.start]:02x} at column {col}); "
                         "save the file as UTF-8") from None


def _no_duplicate_keys(node: yaml.Node, path: Path, loc: Loc = ()) -> None:
    """YAML lets a later key replace an earlier one silently; a suite may not."""
    if isinstance(node, yaml.MappingNode):
        seen: dict[Any, int] = {}
        for k, v in node.value:
            key = k.value
            line = k.start_mark.line + 1
            if key in seen and key != "<<":
                raise SuiteError(f"{path}:{line}: {_field((*loc, key))}: given twice in one mapping (first on "
                                 f"line {seen[key]}); keep one")
            seen[key] = line
            _no_duplicate_keys(v, path, (*loc, key))
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            _no_duplicate_keys(v, path, (*loc, i))


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader that stops composing past ``MAX_NODES`` nodes or ``MAX_DEPTH``
    levels (before the composer's own recursion fails, and before a large file is parsed to
    its end), and reads ``1e-3`` as a number, as YAML 1.2 does: with strict numbers
    (``suite.strict``), ``lr: 1e-3`` would otherwise be refused as text."""

    def __init__(self, text: str, path: Path):
        super().__init__(text)
        self.suite_path, self.nodes, self.depth = path, 0, 0

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        self.nodes += 1
        self.depth += 1
        try:
            line = self.peek_event().start_mark.line + 1
            if self.nodes > MAX_NODES:
                raise SuiteError(f"{self.suite_path}:{line}: more than {MAX_NODES} values; the suites in suites/ "
                                 "have a few hundred")
            if self.depth > MAX_DEPTH:
                raise SuiteError(f"{self.suite_path}:{line}: nested more than {MAX_DEPTH} levels deep; a suite "
                                 "needs fewer than 10")
            return super().compose_node(parent, index)
        finally:
            self.depth -= 1


_Loader.add_implicit_resolver("tag:yaml.org,2002:float",
                              re.compile(r"^[-+]?[0-9][0-9_]*(\.[0-9_]*)?[eE][-+]?[0-9]+$"), list("-+0123456789"))


def _check_size(node: yaml.Node, path: Path, loc: Loc = (), path_ids: frozenset[int] = frozenset(),
                count: list[int] | None = None, top: str = "") -> None:
    """Bound the tree as it would be built, each use of an alias (``*name``) counting its
    whole value again, so that aliases of aliases cannot multiply into billions of values:
    at most ``MAX_NODES`` values and ``MAX_DEPTH`` levels, no alias inside the value it
    names, and keys that are plain scalars. The composer has bounded the text itself."""
    count = [0] if count is None else count
    count[0] += 1
    line = node.start_mark.line + 1
    at = top or f"{path}:{line}"  # the top-level field, at its line (an alias's own line is its anchor's)
    if count[0] > MAX_NODES:
        raise SuiteError(f"{at}: expands to more than {MAX_NODES} values, each use of an alias (*name) "
                         "counted in full; the suites in suites/ have a few hundred. Aliases of aliases grow "
                         "exponentially: write the values out, or use fewer levels of aliases")
    if len(loc) >= MAX_DEPTH:
        raise SuiteError(f"{at}: nested more than {MAX_DEPTH} levels deep (through aliases); a suite needs "
                         "fewer than 10")
    if not isinstance(node, (yaml.MappingNode, yaml.SequenceNode)):
        return
    if id(node) in path_ids:
        raise SuiteError(f"{path}:{line}: {_field(loc)}: an alias (*name) used inside the value it names, which "
                         "would be endless; a suite is a tree of values")
    inner = path_ids | {id(node)}
    if isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            _check_size(v, path, (*loc, i), inner, count, top)
        return
    for k, v in node.value:
        if not isinstance(k, yaml.ScalarNode):
            raise SuiteError(f"{path}:{k.start_mark.line + 1}: {_field(loc) or 'suite'}: a key that is a list or "
                             "a mapping; keys are names")
        count[0] += 1
        _check_size(v, path, (*loc, k.value), inner, count,
                    top or f"{path}:{k.start_mark.line + 1}: {_field((k.value,))}")


def _read(path: Path) -> tuple[dict[str, Any], dict[Loc, int]]:
    text = _text(path)
    loader = _Loader(text, path)
    try:
        node = loader.get_single_node()
        data = None
        if node is not None:
            _check_size(node, path)
            _no_duplicate_keys(node, path)
            data = loader.construct_document(node)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f":{mark.line + 1}" if mark else ""
        raise SuiteError(f"{path}{where}: not valid YAML ({getattr(e, 'problem', e)})") from None
    finally:
        loader.dispose()
    if not isinstance(data, dict):
        raise SuiteError(f"{path}: a suite is a mapping of fields (name, tasks, demos, methods, ...)")
    return data, (_lines(node) if node is not None else {})


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Deep merge of mappings; lists and scalars of ``over`` replace those of ``base``."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _resolve_extends(path: Path, seen: tuple[Path, ...] = ()) -> tuple[dict[str, Any], dict[Loc, int]]:
    path = path.resolve()
    if path in seen:
        chain = " -> ".join(str(p) for p in (*seen, path))
        raise SuiteError(f"{path}: extends itself ({chain})")
    data, lines = _read(path)
    parent = data.pop("extends", None)
    if parent is None:
        return data, lines
    if not isinstance(parent, str):
        raise SuiteError(f"{path}:{lines.get(('extends',), '?')}: extends: must be a path to a suite file")
    base, _ = _resolve_extends((path.parent / parent), (*seen, path))
    return _merge(base, data), lines


def _short(v: Any, limit: int = 60) -> str:
    """``v`` as a message shows it: text plain (as in the YAML), anything else its repr, cut to ``limit``."""
    text = v if isinstance(v, str) else repr(v)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def unknown_option(name: Any, allowed: list[str]) -> str:
    """The message for an option a model does not have: its name, the nearest one, and all of them."""
    close = difflib.get_close_matches(str(name), allowed, n=1)
    hint = f" (did you mean {close[0]}?)" if close else ""
    return f"unknown option {name!r}{hint}; the options here are: {', '.join(allowed)}"


def _grid_problems(i: int, entry: dict[str, Any]) -> list[tuple[Loc, str]]:
    """What is wrong with the ``grid:`` of ``methods[i]``, each with its location."""
    grid, here = entry[GRID_KEY], ("methods", i, GRID_KEY)
    if not isinstance(grid, dict):
        return [(here, "should map option names to lists of values, e.g. grid: {weighting: [linear, exponential]}"
                       f" (got {_short(repr(grid))})")]
    if not grid:
        return [(here, "an empty mapping; a grid names at least one option, each with a list of values")]
    allowed = [f for f in _schema().Method.model_fields if f != GRID_KEY]
    problems = []
    for k, v in grid.items():
        at = (*here, k)
        if k not in allowed and k not in _schema().RENAMED:  # a renamed option gets its own message from Method
            problems.append((at, unknown_option(k, allowed)))
        elif k in entry:
            problems.append((at, f"given both in the grid and beside it ({k}: {_short(entry[k])}); give it in one "
                                 "place"))
        elif not isinstance(v, list):
            problems.append((at, f"not a list; a grid axis lists the values to try, e.g. {k}: [{_short(v, 30)}]"
                                 f" (got {_short(repr(v))})"))
        elif not v:
            problems.append((at, "an empty list; a grid axis lists at least one value"))
    return problems


def _expand_methods(raw: Any) -> tuple[Any, dict[int, Loc], list[tuple[Loc, str]]]:
    """Shorthands and grids -> a flat list of method dicts, each one's source location, and
    the problems of the grids (located; nothing is expanded from a grid that has one)."""
    if not isinstance(raw, list):
        return raw, {}, []
    flat: list[Any] = []
    origin: dict[int, Loc] = {}
    problems: list[tuple[Loc, str]] = []
    for i, entry in enumerate(raw):
        if isinstance(entry, str):  # "object_frame" or "msg:<composer>:<weighting>"
            parts = entry.split(":")
            entry = (dict(composer=parts[1], weighting=parts[2]) if len(parts) == 3 and parts[0] == "msg"
                     else dict(baseline=entry))
        if isinstance(entry, dict) and GRID_KEY in entry:
            bad = _grid_problems(i, entry)
            grid = entry[GRID_KEY]
            n = 0 if bad else math.prod(len(v) for v in grid.values())
            if not bad and len(flat) + n > MAX_METHODS:
                sizes = " x ".join(str(len(v)) for v in grid.values())
                bad = [(("methods", i, GRID_KEY), f"makes {n} methods ({sizes}), and a suite has at most "
                                                  f"{MAX_METHODS} methods; split it into smaller suites")]
            if bad:
                problems += bad
                continue
            fixed = {k: v for k, v in entry.items() if k != GRID_KEY}
            for combo in itertools.product(*grid.values()):
                origin[len(flat)] = (i, GRID_KEY, *grid)  # errors in these fields point at the grid
                flat.append({**fixed, **dict(zip(grid, combo))})
        else:
            if len(flat) >= MAX_METHODS:
                problems.append((("methods", i), f"more than {MAX_METHODS} methods; a suite has at most "
                                                 f"{MAX_METHODS}: split it into smaller suites"))
                break
            origin[len(flat)] = (i,)
            flat.append(entry)
    return flat, origin, problems


def _model_at(loc: Loc) -> Any:
    """The pydantic model that holds the field at ``loc`` (a validation error's location), or None."""
    t: Any = _schema().Suite
    for part in loc[:-1]:
        while typing.get_origin(t) in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(t) if a is not type(None)]
            t = args[0] if len(args) == 1 else None
        if isinstance(part, int) and typing.get_origin(t) in (list, tuple):
            t = typing.get_args(t)[0]
        elif isinstance(t, type) and issubclass(t, _schema().Strict) and part in t.model_fields:
            t = t.model_fields[part].annotation
        else:
            return None
    return t if isinstance(t, type) and issubclass(t, _schema().Strict) else None


def _located(path: Path, lines: dict[Loc, int], loc: Loc, msg: str) -> str:
    """``file:line: field: msg``, the line that of the nearest key at or above ``loc``."""
    line = next((lines[loc[:n]] for n in range(len(loc), 0, -1) if loc[:n] in lines), None)
    where = f"{path}:{line}" if line else str(path)
    return f"{where}: {_field(loc) or 'suite'}: {msg}"


def _format(e: ValidationError, path: Path, lines: dict[Loc, int], origin: dict[int, Loc]) -> str:
    msgs = []
    for err in e.errors():
        loc = tuple(err["loc"])
        cause = (err.get("ctx") or {}).get("error")
        if isinstance(cause, _schema().FieldError):  # a check that names a field below the validated one
            loc = (*loc, *cause.loc)
        if loc[:1] == ("methods",) and len(loc) > 1 and isinstance(loc[1], int):
            src = origin.get(loc[1], (loc[1],))
            if len(src) > 2 and src[1] == GRID_KEY:  # an expanded grid entry
                rest = loc[2:]
                src = (src[0], GRID_KEY) if rest and rest[0] in src[2:] else src[:1]
            loc = ("methods", *src, *loc[2:])
        msg = err["msg"].removeprefix("Value error, ")
        model = _model_at(tuple(err["loc"])) if err["type"] == "extra_forbidden" else None
        got = err.get("input")
        shown = "" if err["type"] in ("missing", "value_error") or isinstance(got, dict) else f" (got {got!r})"
        if model is not None:  # the value of an unknown option says nothing: the names do
            msg, shown = unknown_option(err["loc"][-1], list(model.model_fields)), ""
        text = _located(path, lines, loc, msg + shown)
        if text not in msgs:  # a grid repeats one error in each combination
            msgs.append(text)
    return "\n".join(msgs)


def select_tasks(tasks: Any, wanted: list[str]) -> list[Any]:
    """The suite's task entries that the command line's ``--tasks`` names: every entry of a
    task given by name (each of its levels, with its env kwargs), the one entry given by its
    label (``PickCube@wide``); a task the suite does not list is added as named."""
    entries = tasks if isinstance(tasks, list) else []

    def name_and_label(entry: Any) -> tuple[Any, Any]:
        if isinstance(entry, str):
            return entry.partition(LEVEL_SEP)[0], entry
        if isinstance(entry, dict):
            name, level = entry.get("name"), entry.get("level", DEFAULT_LEVEL)
            return name, name if level == DEFAULT_LEVEL else f"{name}{LEVEL_SEP}{level}"
        return None, None

    out: list[Any] = []
    for w in wanted:
        found = [e for e in entries if w in name_and_label(e)]
        for e in found or [w]:
            if not any(e is o for o in out):
                out.append(e)
    return out


def load_suite(path: str | Path, overrides: dict[str, Any] | None = None) -> Suite:
    """Read, merge, expand and validate a suite file; ``overrides`` replace top-level fields
    (``eval`` merges), as the command line's --seeds/--episodes do; ``tasks`` picks the
    suite's entries of the tasks it names (:func:`select_tasks`), as --tasks does."""
    path = Path(path)
    data, lines = _resolve_extends(path)
    for k, v in (overrides or {}).items():
        if k == "tasks":
            data[k] = select_tasks(data.get(k), v)
            continue
        data[k] = _merge(data.get(k) or {}, v) if isinstance(v, dict) else v
    origin: dict[int, Loc] = {}
    if "methods" in data:
        data["methods"], origin, problems = _expand_methods(data["methods"])
        if problems:
            raise SuiteError("\n".join(_located(path, lines, loc, msg) for loc, msg in problems))
    try:
        return _schema().Suite.model_validate(data)
    except ValidationError as e:
        raise SuiteError(_format(e, path, lines, origin)) from None


def parse_method(text: str) -> Method:
    """A method from its command-line shorthand (``object_frame``, ``msg:flow:exponential``)."""
    flat, _, _ = _expand_methods([text])
    try:
        return _schema().Method.model_validate(flat[0])
    except ValidationError as e:
        raise SuiteError(f"method {text!r}: " + "; ".join(x["msg"] for x in e.errors())) from None
