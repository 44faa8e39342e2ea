"""The task registry: every module of ``msgbench.tasks.library`` defines one ``SPEC``, registered
here when the registry is first asked (the library never imports the registry)."""

from __future__ import annotations

import importlib
import pkgutil

import msgbench.tasks.library as library
from msgbench.tasks.spec import TaskSpec

_TASKS: dict[str, TaskSpec] = {}
_LOADED = False


class UnknownTaskError(KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; we want it plain
        return str(self.args[0])


def register(spec: TaskSpec) -> TaskSpec:
    """Add a spec; a second spec with the same name is an error."""
    if spec.name in _TASKS and _TASKS[spec.name] is not spec:
        raise ValueError(f"task {spec.name!r} is registered twice")
    _TASKS[spec.name] = spec
    return spec


def _load_library() -> None:
    global _LOADED
    if _LOADED:
        return
    for info in pkgutil.iter_modules(library.__path__):
        module = importlib.import_module(f"{library.__name__}.{info.name}")
        spec = getattr(module, "SPEC", None)
        if not isinstance(spec, TaskSpec):
            raise TypeError(f"{module.__name__} must define SPEC, its TaskSpec (got {spec!r})")
        register(spec)
    _LOADED = True


def all_tasks() -> dict[str, TaskSpec]:
    """Every registered task, by name, sorted."""
    _load_library()
    return dict(sorted(_TASKS.items()))


def get_task(name: str) -> TaskSpec:
    """The spec of a task, by msgbench name or ManiSkill env id."""
    tasks = all_tasks()
    if name in tasks:
        return tasks[name]
    for spec in tasks.values():
        if spec.env_id == name:
            return spec
    raise UnknownTaskError(f"unknown task {name!r}; known tasks: {', '.join(tasks)}")
