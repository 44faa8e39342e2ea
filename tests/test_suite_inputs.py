"""Hostile and mistaken suite files, through `msgbench validate`: YAML bounds (alias bombs,
deep nesting, alias loops), strict integers, floats and booleans, and grid errors that name
the axis. The command runs in this process (tests/conftest.py's ``msgbench_cli``), but for the
alias bomb, a real `python -m msgbench validate` that must end at once and not hang."""

import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import yaml

from msgbench.suite.loader import MAX_DEPTH, MAX_NODES, load_suite

REPO = Path(__file__).resolve().parents[1]

HEAD = """\
name: t
tasks: [PickCube]
demos: [5]
"""
GOOD = HEAD + "methods:\n  - object_frame\n"


def validate_process(path: Path, timeout: float = 60) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "msgbench", "validate", str(path)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)
    return proc, time.monotonic() - t0


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "s.yaml"
    p.write_text(textwrap.dedent(text))
    return p


def _refused(cli, tmp_path: Path, text: str, expected: list[str]) -> str:
    path = write(tmp_path, text)
    result = cli("validate", path)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.stderr and str(path) in result.stderr
    for part in expected:
        assert part in result.stderr, f"{part!r} not in {result.stderr!r}"
    return result.stderr


def billion_laughs(levels: int = 9) -> str:
    names = "abcdefghijklmnop"[:levels]
    lines = [GOOD.rstrip("\n"), f"a: &a [{', '.join(['lol'] * 9)}]"]
    lines += [f"{n}: &{n} [{', '.join([f'*{p}'] * 9)}]" for p, n in zip(names, names[1:])]
    return "\n".join(lines) + "\n"


# ---- bounds on the YAML tree ----

def test_an_alias_bomb_exits_2_at_once_naming_the_file(tmp_path):
    path = write(tmp_path, billion_laughs())
    assert path.stat().st_size < 1000  # 9^9 values when expanded
    proc, seconds = validate_process(path, timeout=30)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert str(path) in proc.stderr and "Traceback" not in proc.stderr
    assert f"expands to more than {MAX_NODES} values" in proc.stderr and "alias" in proc.stderr
    assert seconds < 10  # a guard against hanging (it took minutes), not a timing


@pytest.mark.parametrize("case, text, expected", [
    ("deep nesting", "name: t\nx: " + "[" * 5000 + "]" * 5000 + "\n", [f"nested more than {MAX_DEPTH} levels"]),
    ("deep through aliases", "name: t\na: &a " + "[" * 20 + "1" + "]" * 20 + "\nb: " + "[" * 20 + "*a"
     + "]" * 20 + "\n", [":3: b:", f"nested more than {MAX_DEPTH} levels deep (through aliases)"]),
    ("an alias inside itself", "name: t\nx: &a [1, *a]\n", [":2: x[1]:", "used inside the value it names"]),
    ("a key that is a list", "name: t\n? [a, b]\n: 1\n", [":2:", "a key that is a list or a mapping"]),
])
def test_trees_over_the_bounds_exit_2(msgbench_cli, tmp_path, case, text, expected):
    _refused(msgbench_cli, tmp_path, text, expected)


def _size(node, depth=0):
    children = [c for kv in node.value for c in kv] if isinstance(node, yaml.MappingNode) else (
        node.value if isinstance(node, yaml.SequenceNode) else [])
    sizes = [_size(c, depth + 1) for c in children]
    return 1 + sum(n for n, _ in sizes), max([depth, *(d for _, d in sizes)])


def test_the_bounds_leave_every_shipped_suite_far_inside(msgbench_cli):
    files = sorted((REPO / "suites").glob("*.yaml"))
    assert files
    for f in files:
        nodes, depth = _size(yaml.compose(f.read_text()))
        assert nodes * 100 < MAX_NODES and depth * 4 < MAX_DEPTH, (f, nodes, depth)
    result = msgbench_cli("list", "suites", "--json")
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    assert len(rows) == len(files) and [r["error"] for r in rows] == [None] * len(files)


# ---- strict integers, floats and booleans ----

STRICT = {
    "a boolean for episodes": (GOOD + "eval: {episodes: true}\n",
                               [":6: eval.episodes:", "valid integer", "not true or false"]),
    "a boolean among demo counts": (GOOD.replace("[5]", "[5, true]"), [":3: demos[1]:", "not true or false"]),
    "a boolean for mcmc_steps": (HEAD + "methods:\n  - {composer: mcmc, weighting: linear, mcmc_steps: false}\n",
                                 [":5: methods[0].mcmc_steps:", "valid integer", "(got False)"]),
    "text for an integer": (GOOD + "seeds: ['3']\n", [":6: seeds[0]:", "not text: write it without quotes"]),
    "a boolean for a float": (HEAD + "methods:\n  - {composer: mcmc, weighting: linear, eta: true}\n",
                              [":5: methods[0].eta:", "should be a number, not true or false"]),
    "text for a float": (GOOD + "train: {lr: '0.001'}\n", [":6: train.lr:", "should be a number, not text"]),
    "an integral float for an integer": (GOOD + "train: {steps: 2.0}\n",
                                         [":6: train.steps:", "valid integer", "write 2, not 2.0"]),
    "a fraction for an integer": (GOOD + "train: {batch: 2.5}\n", [":6: train.batch:", "(got 2.5)"]),
    "text in a tuple of integers": (GOOD + "model: {down_dims: [32, '64']}\n", [":6: model.down_dims[1]:"]),
    "a number for a boolean": (HEAD + "methods:\n  - {composer: flow, weighting: linear, condition: 1}\n",
                               [":5: methods[0].condition:", "should be true or false"]),
}


@pytest.mark.parametrize("case", list(STRICT))
def test_bools_numbers_and_text_are_not_converted(msgbench_cli, tmp_path, case):
    text, expected = STRICT[case]
    _refused(msgbench_cli, tmp_path, text, expected)


def test_an_integer_or_exponent_where_a_float_is_wanted_is_a_float(msgbench_cli, tmp_path):
    path = write(tmp_path, HEAD + "methods:\n  - {composer: mcmc, weighting: linear, eta: 1}\n"
                 "train: {lr: 1e-4, epochs: 2}\nperception: {min_confidence: 1}\n")
    result = msgbench_cli("validate", path)
    assert result.exit_code == 0, result.output
    s = load_suite(path)
    assert (s.train.lr, s.train.epochs, s.methods[0].eta, s.perception.min_confidence) == (1e-4, 2.0, 1.0, 1.0)
    assert all(isinstance(v, float) for v in (s.train.lr, s.train.epochs, s.methods[0].eta))


# ---- grids ----

GRIDS = {
    "an empty axis": ("  - {composer: flow, grid: {weighting: []}}\n",
                      [":5: methods[0].grid.weighting: an empty list; a grid axis lists at least one value"]),
    "an empty grid": ("  - {composer: flow, grid: {}}\n", [":5: methods[0].grid: an empty mapping"]),
    "a grid that is not a mapping": ("  - {composer: flow, grid: [linear, exponential]}\n",
                                     [":5: methods[0].grid: should map option names to lists of values"]),
    "an axis that is not a list": ("  - {composer: flow, grid: {weighting: linear}}\n",
                                   [":5: methods[0].grid.weighting: not a list", "weighting: [linear]"]),
    "an unknown option": ("  - composer: flow\n    grid:\n      weighting: [linear]\n      wieghting: [linear]\n",
                          [":8: methods[0].grid.wieghting: unknown option 'wieghting' (did you mean weighting?)",
                           "the options here are: name, baseline, composer, weighting,", "mcmc_steps"]),
    "an option in the grid and beside it": ("  - {composer: flow, weighting: linear, grid: {weighting: [linear]}}\n",
                                            [":5: methods[0].grid.weighting: given both in the grid and beside it"]),
    "a grid of too many methods": (
        "  - composer: flow\n    grid:\n" + "".join(f"      {k}: [{', '.join(map(str, range(1, 11)))}]\n"
                                                for k in ("steps", "particles", "mcmc_steps"))
        + "      weighting: [linear, exponential]\n",
        [":6: methods[0].grid: makes 2000 methods (10 x 10 x 10 x 2)", "at most 1000 methods"]),
}


@pytest.mark.parametrize("case", list(GRIDS))
def test_grid_errors_name_the_axis_and_the_problem(msgbench_cli, tmp_path, case):
    entries, expected = GRIDS[case]
    out = _refused(msgbench_cli, tmp_path, HEAD + "methods:\n" + entries, expected)
    assert "Extra inputs" not in out and "grid.grid" not in out


def test_every_bad_grid_is_reported_at_once(msgbench_cli, tmp_path):
    out = _refused(msgbench_cli, tmp_path, HEAD + "methods:\n  - {composer: flow, grid: {weighting: []}}\n"
                   "  - {composer: flow, grid: {weighting: linear}}\n",
                   [":5: methods[0].grid.weighting", ":6: methods[1].grid.weighting"])
    assert len(out.strip().splitlines()) == 2


def test_an_unknown_option_outside_a_grid_names_the_allowed_ones(msgbench_cli, tmp_path):
    _refused(msgbench_cli, tmp_path, HEAD + "methods:\n  - {composer: flow, weighting: linear, particels: 3}\n",
             [":5: methods[0].particels: unknown option 'particels' (did you mean particles?)",
              "the options here are: name, baseline, composer, weighting,"])
