import os

import pytest

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

# The slowest modules, slowest first (measured with --durations on the 2-core machine). They
# are collected first, so that xdist's workers, which take the next module as they free up,
# start the long ones early and end at about the same time.
SLOWEST_FIRST = ("test_suite_run", "test_driver", "test_policy_real", "test_batched_eval", "test_tasks",
                 "test_perception_sim", "test_viz", "test_compose_mixture", "test_floor")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))  # stable: the rest keep their order


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """One torch thread, as in the benchmarks: on the shared 2-core machine two threads per
    process made small ops up to 20x slower."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def demo_cache(tmp_path_factory):
    """A cache root of this test session: demos recorded once and shared by tests."""
    return tmp_path_factory.mktemp("msgbench_cache")


@pytest.fixture(scope="session")
def made_once(tmp_path_factory):
    """The folder where this test run's demos and test streams are made once for all its
    xdist workers (tests/made_once.py)."""
    from tests.made_once import MadeOnce

    base = tmp_path_factory.getbasetemp()  # an xdist worker's is inside the run's
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "made_once"
    root.mkdir(exist_ok=True)
    return MadeOnce(root)


@pytest.fixture(scope="session")
def pick_demos(demo_cache, made_once):
    """Three real PickCube expert demos (seeds 0, 1, 2), recorded in ManiSkill, in the
    session's cache."""
    from msgbench.tasks.registry import get_task

    return made_once.demos(get_task("PickCube"), 3, 0, into=demo_cache)


@pytest.fixture(scope="session")
def trained_streams(demo_cache, made_once):
    """``trained_streams(stream_set)``: the streams of a set of tests/streams.py, each trained
    once per test run, by the first test of any worker that asks for it, and copied into the
    session's cache."""
    from tests.streams import TrainedStreams

    sets = {}

    def get(stream_set):
        if stream_set not in sets:
            sets[stream_set] = TrainedStreams(stream_set, demo_cache, made_once)
        return sets[stream_set]

    return get


@pytest.fixture
def msgbench_cli(monkeypatch):
    """``msgbench_cli(*args, env=None)``: the ``msgbench`` command run in this process through
    click's test runner (the command's own code, its exit code and its stdout and stderr
    apart: ``.exit_code``, ``.stdout``, ``.stderr``), from the repository root, as the
    subprocess tests run it. An exception the command does not handle fails the test with
    its traceback. For a check where the process matters (a hang, a lock held by another
    process, what an import pulls in) the tests start a real process instead."""
    from pathlib import Path

    from typer.testing import CliRunner

    from msgbench.cli import app

    monkeypatch.chdir(Path(__file__).resolve().parents[1])

    def invoke(*args, env: dict | None = None):
        return CliRunner().invoke(app, [str(a) for a in args], env=env, catch_exceptions=False)

    return invoke
