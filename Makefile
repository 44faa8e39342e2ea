# The two commands of the README. Both set up first (idempotent, fast when nothing changed).
.PHONY: setup run test test-fast lint

setup:
	bash scripts/setup.sh

# The report is written even when a cell failed; the exit status is the run's.
run: setup
	.venv/bin/msgbench run suites/smoke.yaml; status=$$?; .venv/bin/msgbench report smoke && exit $$status

# The test modules on every core (a module's tests stay together: they share its fixtures).
test: setup
	.venv/bin/python -m pytest -q -n auto --dist loadfile

# The linter and the import contracts alone (the tests run them too: tests/test_lint.py).
lint: setup
	.venv/bin/ruff check . && .venv/bin/lint-imports --no-cache

# Fast local subset: skips simulator/Ray/training tests.
test-fast: setup
	.venv/bin/python -m pytest -q -m "not slow"
