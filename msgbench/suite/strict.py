"""Strict scalars for suite fields: no silent conversions between booleans, numbers and text.

pydantic's default (lax) mode reads ``episodes: true`` as 1, ``demos: ["3"]`` as [3] and
``mcmc_steps: 2.0`` as 2. A suite that says so almost always means something else, so a
field typed ``int`` takes a whole number only, ``float`` a number (an integer is fine:
``lr: 1``), and ``bool`` true or false only. :func:`check` walks a field's annotation
(``int``, ``int | None``, ``list[int]``, ``tuple[int, ...]``, ...) and raises a
:class:`~msgbench.suite.schema.FieldError`-like error at the offending element.
"""

from __future__ import annotations

import types
import typing
from typing import Any

_UNIONS = (typing.Union, types.UnionType)
_SEQUENCES = (list, tuple, set, frozenset)


class ScalarError(ValueError):
    """A value of the wrong kind; ``loc`` is its path below the field (list indices)."""

    def __init__(self, loc: tuple[Any, ...], msg: str):
        super().__init__(msg)
        self.loc = loc


def _shown(v: Any) -> str:
    return f" (got {v!r})"


def _as_number(text: str) -> int | float | None:
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return None


def _int_problem(v: Any) -> str | None:
    if isinstance(v, bool):
        return "should be a valid integer (a whole number), not true or false" + _shown(v)
    if isinstance(v, int):
        return None
    if isinstance(v, float) and v.is_integer():
        return f"should be a valid integer (a whole number): write {int(v)}, not {v!r}" + _shown(v)
    if isinstance(v, str):
        hint = ": write it without quotes" if isinstance(_as_number(v.strip()), int) else ""
        return f"should be a valid integer (a whole number), not text{hint}" + _shown(v)
    return "should be a valid integer (a whole number)" + _shown(v)


def _float_problem(v: Any) -> str | None:
    if isinstance(v, bool):
        return "should be a number, not true or false" + _shown(v)
    if isinstance(v, (int, float)):
        return None
    if isinstance(v, str):
        hint = ": write it without quotes" if _as_number(v.strip()) is not None else ""
        return f"should be a number, not text{hint}" + _shown(v)
    return "should be a number" + _shown(v)


def _bool_problem(v: Any) -> str | None:
    if isinstance(v, bool):
        return None
    return "should be true or false" + _shown(v)


_SCALARS = {bool: _bool_problem, int: _int_problem, float: _float_problem}


def check(annotation: Any, value: Any, loc: tuple[Any, ...] = ()) -> None:
    """Raise :class:`ScalarError` where ``value`` holds a bool, number or text of the wrong
    kind for ``annotation``. Anything else (models, literals, mappings, ``Any``) is left
    to pydantic."""
    origin = typing.get_origin(annotation)
    if origin in _UNIONS:
        if value is None and type(None) in typing.get_args(annotation):
            return
        scalars = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(scalars) == 1:  # X | None: checked as X
            check(scalars[0], value, loc)
        return
    if annotation in _SCALARS:
        problem = _SCALARS[annotation](value)
        if problem:
            raise ScalarError(loc, problem)
        return
    if origin in _SEQUENCES and isinstance(value, (list, tuple)):
        args = [a for a in typing.get_args(annotation) if a is not Ellipsis]
        if len(args) == 1:  # list[X], tuple[X, ...]
            for i, item in enumerate(value):
                check(args[0], item, (*loc, i))
