# The two commands of the README. Both set up first (idempotent, fast when nothing changed).
.PHONY: setup run test test-fast

setup:
	bash scripts/setup.sh

run: setup
	.venv/bin/msgbench doctor

test: setup
	.venv/bin/python -m pytest -q

# Fast local subset: skips simulator/Ray/training tests.
test-fast: setup
	.venv/bin/python -m pytest -q -m "not slow"
