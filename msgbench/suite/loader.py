"""Load a suite file: YAML -> ``extends:`` merge -> shorthands and grids expanded -> pydantic.

Every error is a :class:`SuiteError` whose message names the file, the line where the
YAML has one, the field, and what is allowed.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from msgbench.suite.schema import FieldError, Method, Suite

Loc = tuple[Any, ...]
GRID_KEY = "grid"
MAX_BYTES = 1 << 20  # a suite is a page of YAML; anything larger is not one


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


def _read(path: Path) -> tuple[dict[str, Any], dict[Loc, int]]:
    text = _text(path)
    try:
        node = yaml.compose(text)
        if node is not None:
            _no_duplicate_keys(node, path)
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f":{mark.line + 1}" if mark else ""
        raise SuiteError(f"{path}{where}: not valid YAML ({getattr(e, 'problem', e)})") from None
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


def _expand_methods(raw: Any) -> tuple[Any, dict[int, Loc]]:
    """Shorthands and grids -> a flat list of method dicts, plus each one's source location."""
    if not isinstance(raw, list):
        return raw, {}
    flat, origin = [], {}
    for i, entry in enumerate(raw):
        if isinstance(entry, str):  # "object_frame" or "msg:<composer>:<weighting>"
            parts = entry.split(":")
            entry = (dict(composer=parts[1], weighting=parts[2]) if len(parts) == 3 and parts[0] == "msg"
                     else dict(baseline=entry))
        if isinstance(entry, dict) and GRID_KEY in entry:
            grid = entry[GRID_KEY]
            fixed = {k: v for k, v in entry.items() if k != GRID_KEY}
            if not isinstance(grid, dict) or not grid or not all(isinstance(v, list) and v for v in grid.values()):
                origin[len(flat)] = (i, GRID_KEY)
                flat.append({"grid": "must map option names to non-empty lists"})
                continue
            for combo in itertools.product(*grid.values()):
                origin[len(flat)] = (i, GRID_KEY, *grid)  # errors in these fields point at the grid
                flat.append({**fixed, **dict(zip(grid, combo))})
        else:
            origin[len(flat)] = (i,)
            flat.append(entry)
    return flat, origin


def _format(e: ValidationError, path: Path, lines: dict[Loc, int], origin: dict[int, Loc]) -> str:
    msgs = []
    for err in e.errors():
        loc = tuple(err["loc"])
        cause = (err.get("ctx") or {}).get("error")
        if isinstance(cause, FieldError):  # a check that names a field below the validated one
            loc = (*loc, *cause.loc)
        if loc[:1] == ("methods",) and len(loc) > 1 and isinstance(loc[1], int):
            src = origin.get(loc[1], (loc[1],))
            if len(src) > 2 and src[1] == GRID_KEY:  # an expanded grid entry
                rest = loc[2:]
                src = (src[0], GRID_KEY) if rest and rest[0] in src[2:] else src[:1]
            loc = ("methods", *src, *loc[2:])
        line = next((lines[loc[:n]] for n in range(len(loc), 0, -1) if loc[:n] in lines), None)
        field = _field(loc)
        msg = err["msg"].removeprefix("Value error, ")
        got = err.get("input")
        shown = "" if err["type"] in ("missing", "value_error") or isinstance(got, dict) else f" (got {got!r})"
        where = f"{path}:{line}" if line else str(path)
        text = f"{where}: {field or 'suite'}: {msg}{shown}"
        if text not in msgs:  # a grid repeats one error in each combination
            msgs.append(text)
    return "\n".join(msgs)


def load_suite(path: str | Path, overrides: dict[str, Any] | None = None) -> Suite:
    """Read, merge, expand and validate a suite file; ``overrides`` replace top-level fields
    (``eval`` merges), as the command line's --tasks/--seeds/--episodes do."""
    path = Path(path)
    data, lines = _resolve_extends(path)
    for k, v in (overrides or {}).items():
        data[k] = _merge(data.get(k) or {}, v) if isinstance(v, dict) else v
    origin: dict[int, Loc] = {}
    if "methods" in data:
        data["methods"], origin = _expand_methods(data["methods"])
    try:
        return Suite.model_validate(data)
    except ValidationError as e:
        raise SuiteError(_format(e, path, lines, origin)) from None


def parse_method(text: str) -> Method:
    """A method from its command-line shorthand (``object_frame``, ``msg:flow:exponential``)."""
    flat, _ = _expand_methods([text])
    try:
        return Method.model_validate(flat[0])
    except ValidationError as e:
        raise SuiteError(f"method {text!r}: " + "; ".join(x["msg"] for x in e.errors())) from None
