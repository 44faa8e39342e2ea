"""Declarative suites: the YAML schema, its loader, and the plan of cells and stages."""

from msgbench.suite.loader import SuiteError, load_suite, parse_method
from msgbench.suite.schema import Method, Suite

__all__ = ["Method", "Suite", "SuiteError", "load_suite", "parse_method"]
