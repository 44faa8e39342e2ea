import os

import pytest

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")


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
def pick_demos(demo_cache):
    """Three real PickCube expert demos (seeds 0, 1, 2), recorded in ManiSkill."""
    from msgbench.tasks.recording import get_demos
    from msgbench.tasks.registry import get_task

    return get_demos(get_task("PickCube"), 3, 0, root=demo_cache)
