"""Declarative suites: the YAML schema, its loader, and the plan of cells and stages.

The names are loaded on first use: the schema imports torch, and a malformed suite file is
refused before that (``loader``).
"""

__all__ = ["Method", "Suite", "SuiteError", "load_suite", "parse_method"]


def __getattr__(name: str):
    if name in ("SuiteError", "load_suite", "parse_method"):
        from msgbench.suite import loader

        return getattr(loader, name)
    if name in ("Method", "Suite"):
        from msgbench.suite import schema

        return getattr(schema, name)
    raise AttributeError(f"module 'msgbench.suite' has no attribute {name!r}")
