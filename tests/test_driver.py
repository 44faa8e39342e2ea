"""The run driver's rules in this process (``InlineExecutor``), on the real stages and a
tiny real suite: a logged retry, a failed dependency, a real bad option, damaged cache
entries and results rebuilt, an interrupted run resumed. The end-to-end Ray run is
tests/test_suite_run.py."""

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest
from rich.console import Console

from msgbench.checksum import verify_folder
from msgbench.results import read_events
from msgbench.run import rates, stages
from msgbench.run.executor import InlineExecutor
from msgbench.run.runner import Stages, run_plan
from msgbench.suite import load_suite
from msgbench.suite.plan import make_plan

pytestmark = [pytest.mark.slow, pytest.mark.sim]

REPO = Path(__file__).resolve().parents[1]
# the ci suite's PickCube demos (the session's demo set) with two methods: 4 streams, 2 cells
SUITE = f"""extends: {REPO / 'suites' / 'ci.yaml'}
name: drv
methods: [object_frame, msg:ensemble:exponential]
traces: {{episodes: 0}}
"""


def _plan(tmp: Path, text: str = SUITE):
    path = tmp / "drv.yaml"
    path.write_text(text)
    return make_plan(load_suite(path))


def _run(plan, root: Path, stage_fns: Stages | None = None):
    return run_plan(plan, root / "results" / plan.suite.name, workers=1, threads=1, cache=root / "cache",
                    console=Console(file=open("/dev/null", "w")), progress=False, stage_fns=stage_fns,
                    executor=InlineExecutor())


def _events(plan, root: Path, kind: str | None = None, last_run: bool = True) -> list[dict]:
    events = read_events(root / "results" / plan.suite.name)
    if last_run:
        events = [e for e in events if e["run"] == events[-1]["run"]]
    return [e for e in events if kind is None or e["event"] == kind]


@pytest.fixture(scope="module")
def done_run(tmp_path_factory, pick_demos, demo_cache):
    """The suite run to the end in this process, in a cache of its own holding the demos."""
    root = tmp_path_factory.mktemp("driver")
    shutil.copytree(demo_cache / "demos", root / "cache" / "demos")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MSGBENCH_CACHE", str(root / "cache"))
        mp.setenv("MSGBENCH_NODE_CACHE", str(root / "node"))
        mp.setattr("msgbench.policy.train.RESUME_EVERY_S", 0.0)  # each stream saves its state every step
        plan = _plan(root)
        summary = _run(plan, root)
    return root, plan, summary


@pytest.fixture
def copy_of(done_run, tmp_path, monkeypatch):
    """A copy of the finished run's cache and results, as the environment of the test."""
    root, plan, _ = done_run
    shutil.copytree(root / "cache", tmp_path / "cache")
    shutil.copytree(root / "results", tmp_path / "results")
    monkeypatch.setenv("MSGBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("MSGBENCH_NODE_CACHE", str(tmp_path / "node"))
    return tmp_path, make_plan(plan.suite)


def test_an_inline_run_does_every_job_once(done_run):
    root, plan, summary = done_run
    assert (summary.done, summary.failed, summary.skipped) == (2, 0, 0)
    trained = _events(plan, root, "stream_trained")
    assert len(trained) == 4 and not _events(plan, root, "retry")
    # the training states went to the node's cache and were removed with the streams saved
    assert all(e["resumed_at"] == 0 for e in trained) and (root / "node" / "training").is_dir()
    assert not list((root / "node" / "training").rglob("*.pt"))
    # each job's CPU and wall seconds, and the share of its cores they make, in the rates
    assert all(0 < e["cpu_seconds"] and e["threads"] >= 1 for e in trained)
    shares = rates.load_rates(root / "cache")[rates.CORE_SHARE]
    assert set(shares) == {"training", "evaluation"} and all(0 < v <= 1 for v in shares.values())
    # one worker: the object-frame cell (the suite's first) runs as soon as its two streams
    # exist, before the MSG cell's other two streams train
    order = [(e["event"], e.get("method")) for e in _events(plan, root)
             if e["event"] in ("stream_trained", "cell_done")]
    assert order == [("stream_trained", None)] * 2 + [("cell_done", "object_frame")] + \
        [("stream_trained", None)] * 2 + [("cell_done", "msg:ensemble:exponential")]
    table = pd.read_parquet(root / "results" / "drv" / "table.parquet")
    assert set(table["status"]) == {"done"} and len(table) == 2
    for key in table["key"]:
        verify_folder(root / "results" / "drv" / "cells" / key, "")


def _remove_streams(root: Path, *names: str) -> None:
    """Remove the cached streams whose files start with these names (e.g. "s1-cube")."""
    paths = [p for p in (root / "cache" / "streams").rglob("*.safetensors") if p.name.startswith(names)]
    assert len(paths) == len(names), paths
    for p in paths:
        p.unlink()


def test_a_failed_attempt_is_retried_and_logged(copy_of):
    """The MSG cell's two streams that the object frame does not use are trained again, and
    each one's first attempt raises: each is retried once (logged with its error), and the
    run completes as if nothing had happened."""
    root, plan = copy_of
    _remove_streams(root, "s0-EE", "s1-cube")
    shutil.rmtree(root / "results")
    tried: set[str] = set()

    def flaky(job, demo_files, threads=1):
        if job.id not in tried:
            tried.add(job.id)
            raise RuntimeError(f"first attempt of {job.choice.frame}")
        return stages.run_stream_job(job, demo_files, threads)

    summary = _run(plan, root, Stages(train=flaky))
    assert (summary.done, summary.failed) == (2, 0)
    retries = _events(plan, root, "retry")
    assert len(retries) == 2 and {e["kind"] for e in retries} == {"streams"}
    assert all(e["attempt"] == 1 and "first attempt of" in e["error"] for e in retries)
    assert len(_events(plan, root, "stream_trained")) == 2


def test_a_failed_stream_fails_the_cells_that_need_it_and_the_rest_complete(copy_of):
    """The cube stream of the carry skill fails on every attempt: the MSG cell, which needs
    it, fails as a dependency with its error; the object-frame cell (goal frame) completes."""
    root, plan = copy_of
    _remove_streams(root, "s1-cube")  # the only stream this run trains
    shutil.rmtree(root / "results")

    def broken(job, demo_files, threads=1):
        if (job.choice.skill, job.choice.frame) == (1, "cube"):
            raise ValueError("no such stream today")
        return stages.run_stream_job(job, demo_files, threads)

    summary = _run(plan, root, Stages(train=broken))
    assert (summary.done, summary.failed) == (1, 1)
    assert len(_events(plan, root, "retry")) == 1  # max_retries: 1
    assert len(_events(plan, root, "streams_failed")) == 1
    table = pd.read_parquet(root / "results" / "drv" / "table.parquet").set_index("method")
    assert table.loc["object_frame", "status"] == "done"
    assert table.loc["msg:ensemble:exponential", "status"] == "failed"
    failed = json.loads(next((root / "results" / "drv" / "cells").glob("*/failed.json")).read_text())
    assert failed["stage"] == "dependency" and "stream cube (skill 1) failed" in failed["error"]
    assert "no such stream today" in failed["error"]


def test_a_real_bad_option_fails_its_task_and_the_suite_completes(copy_of):
    """A gym.make kwarg ManiSkill does not take: its task's demos fail (after a logged
    retry, with ManiSkill's error and traceback), its cells are recorded as failed, the
    other task completes."""
    root, _ = copy_of
    shutil.rmtree(root / "results")
    plan = _plan(root, f"""extends: {REPO / 'suites' / 'ci.yaml'}
name: drv
tasks: [PickCube, {{name: PushCube, env_kwargs: {{no_such_option: 1}}}}]
methods: [object_frame]
traces: {{episodes: 0}}
""")
    summary = _run(plan, root)
    assert (summary.done, summary.failed) == (1, 1)
    table = pd.read_parquet(root / "results" / "drv" / "table.parquet").set_index("task")
    assert table.loc["PickCube", "status"] == "done" and table.loc["PushCube", "status"] == "failed"
    retries = _events(plan, root, "retry")
    assert len(retries) == 1 and retries[0]["kind"] == "demos" and "no_such_option" in retries[0]["error"]
    failed = json.loads(next((root / "results" / "drv" / "cells").glob("*/failed.json")).read_text())
    assert "no_such_option" in failed["error"] and 'File "' in failed["error"] and "\x1b[" not in failed["error"]
    # status and the report count the retry
    from typer.testing import CliRunner

    from msgbench.cli import app

    status = CliRunner().invoke(app, ["status", str(root / "drv.yaml"), "--results", str(root / "results")])
    assert "retries: 1 (1 demos)" in status.output
    report = CliRunner().invoke(app, ["report", "drv", "--results", str(root / "results"), "--out", str(root / "rep")])
    assert report.exit_code == 0, report.output
    md = (root / "rep" / "drv.md").read_text()
    assert "## Failed and missing cells" in md and "failed" in md
    assert "- retries: 1 tasks retried (1 demos" in md


def test_a_tiny_instance_transfer_suite(copy_of):
    """Ground-truth and SIFT keypoint frames on a default and a cluttered textured scene:
    every cell runs, keypoint cells record their frame errors, the report has both tables."""
    from typer.testing import CliRunner

    from msgbench.cli import app

    root, _ = copy_of
    plan = _plan(root, f"""extends: {REPO / 'suites' / 'ci.yaml'}
name: transfer
methods: [object_frame, {{baseline: object_frame, frame_source: sift}}]
variations: {{default: {{textured: true}}, clutter: {{textured: true, clutter: 3}}}}
eval: {{episodes: 1, max_steps: 16}}
traces: {{episodes: 0}}
""")
    summary = _run(plan, root)
    assert (summary.done, summary.failed) == (4, 0) and not _events(plan, root, "stream_trained")
    table = pd.read_parquet(root / "results" / "transfer" / "table.parquet")
    assert len(table) == 4 and set(table["status"]) == {"done"}
    assert set(table["variation"]) == {"default", "clutter"} and set(table["frame_source"]) == {"sim", "sift"}
    for key in table[table["frame_source"] == "sift"]["key"]:
        ep = pd.read_parquet(root / "results" / "transfer" / "cells" / key / "episodes.parquet")
        assert (ep["frame_pos_cm"] < 1.5).all() and (ep["frame_rot_deg"] < 10).all()
    report = CliRunner().invoke(app, ["report", "transfer", "--results", str(root / "results"),
                                      "--out", str(root / "rep")])
    assert report.exit_code == 0, report.output
    md = (root / "rep" / "transfer.md").read_text()
    assert "## Transfer: PickCube (3 demos)" in md and "| method | default | clutter |" in md
    assert "## Frame estimation error" in md and "PickCube (sift)" in md


def _overwrite(path: Path, n: int = 4096) -> None:
    """``n`` bytes in the middle of the file inverted, its length kept."""
    blob = path.read_bytes()
    at = max(0, len(blob) // 2 - n // 2)
    n = min(n, len(blob) - at)
    path.write_bytes(blob[:at] + bytes(b ^ 0xFF for b in blob[at:at + n]) + blob[at + n:])


def test_damaged_cache_entries_and_results_are_rebuilt_and_never_reused(copy_of):
    """4 kB overwritten in the cached demo set, in one cached stream and in a cell's
    episodes, and in the workers' node-local copies of the demos and another stream. The
    rerun logs each damaged entry with its file, records the demos again, retrains that
    one stream, evaluates that one cell again, and the node copies are replaced."""
    root, plan = copy_of
    cache, d = root / "cache", root / "results" / "drv"
    paths = [Path(e["path"]) for e in _events(plan, root, "stream_trained", False)]  # in the first run's cache
    trained = sorted(Path(*p.parts[p.parts.index("streams"):]) for p in paths)
    streams = [cache / p for p in trained]
    (demo_job,) = plan.demo_jobs.values()
    demo_dir = demo_job.path(cache)
    key = next(c.key for c in plan.cells if c.method.is_msg)  # uses all 4 streams
    node = root / "node"  # the workers' node-local cache: a copy of the driver's, then damaged
    shutil.copytree(cache / "demos", node / "demos")
    shutil.copytree(cache / "streams", node / "streams")
    _overwrite(demo_dir / "trajectories.h5")
    _overwrite(streams[0])
    _overwrite(d / "cells" / key / "episodes.parquet", 64)
    _overwrite(node / demo_dir.relative_to(cache) / "trajectories.h5")
    _overwrite(node / trained[1])
    summary = _run(plan, root)
    assert (summary.done, summary.failed, summary.skipped) == (1, 0, 1)
    by = lambda kind: _events(plan, root, kind)  # noqa: E731
    assert [e["path"] for e in by("demos_corrupt")] == [str(demo_dir)]
    assert "trajectories.h5: damaged" in by("demos_corrupt")[0]["error"]
    assert [e["path"] for e in by("stream_corrupt")] == [str(streams[0])]
    assert [e["key"] for e in by("cell_corrupt")] == [key]
    assert "episodes.parquet: damaged" in by("cell_corrupt")[0]["error"]
    assert len(by("demos_recorded")) == 1 and len(by("stream_trained")) == 1 and len(by("stream_cached")) == 3
    assert [e["key"] for e in by("cell_done")] == [key] and not by("cell_failed") and not by("retry")
    verify_folder(demo_dir, "")
    verify_folder(d / "cells" / key, "")
    for name in ("trajectories.h5", "SHA256SUMS"):
        assert (node / demo_dir.relative_to(cache) / name).read_bytes() == (demo_dir / name).read_bytes()
    assert (node / trained[1]).read_bytes() == (cache / trained[1]).read_bytes()


def test_an_interrupted_run_resumes_and_redoes_nothing_that_finished(copy_of):
    """Ctrl-C while the second cell evaluates: the interruption is logged, no cell is half
    written; the rerun evaluates only that cell and trains nothing."""
    root, plan = copy_of
    shutil.rmtree(root / "results")
    calls = []

    def interrupted(cell, demo_files, blobs, threads=1):
        calls.append(cell.key)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return stages.run_cell_job(cell, demo_files, blobs, threads)

    with pytest.raises(KeyboardInterrupt):
        _run(plan, root, Stages(evaluate=interrupted))
    assert _events(plan, root, "run_interrupted")
    cells = root / "results" / "drv" / "cells"
    assert [p.name for p in cells.iterdir()] == [calls[0]]  # only the finished cell, complete
    assert (cells / calls[0] / "metrics.json").is_file() and not list(cells.glob(".*.tmp-*"))
    summary = _run(plan, root)
    assert (summary.done, summary.skipped) == (1, 1)
    assert [e["key"] for e in _events(plan, root, "cell_done")] == [calls[1]]
    assert not _events(plan, root, "stream_trained") and len(_events(plan, root, "stream_cached")) == 4


def test_cells_restored_from_a_report_are_done_on_a_machine_that_never_ran_them(done_run, tmp_path, monkeypatch):
    """A report's kept cells, restored into an empty results folder with an empty cache:
    the run counts them as done, so it records no demos and trains no stream."""
    from msgbench.archive import keep_cells, restore_cells

    root, plan, _ = done_run
    keep_cells(root / "results" / "drv", [c.key for c in plan.cells], tmp_path / "report" / "drv_cells")
    assert restore_cells([tmp_path / "report"], tmp_path / "results").copied == {"drv": 2}
    monkeypatch.setenv("MSGBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("MSGBENCH_NODE_CACHE", str(tmp_path / "node"))
    summary = _run(make_plan(plan.suite), tmp_path)
    assert (summary.done, summary.failed, summary.skipped) == (0, 0, 2)
    assert not _events(plan, tmp_path, "demos_recorded") and not _events(plan, tmp_path, "stream_trained")
    assert not (tmp_path / "cache" / "demos").exists()


def test_the_cli_reports_an_interruption_with_a_resume_hint(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    import msgbench.run.runner as runner
    from msgbench.cli import app

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "run_plan", interrupted)
    result = CliRunner().invoke(app, ["run", str(REPO / "suites" / "ci.yaml"), "--results", str(tmp_path),
                                      "--no-progress"])
    assert result.exit_code == 130, result.output
    assert "rerun the same command to resume" in result.output


def test_a_worker_reuses_its_envs_across_cells_and_results_do_not_change(copy_of):
    """Cell 1 after cell 0 in one worker (their envs kept and rebuilt at reset) gives the
    rows cell 1 gets in a fresh worker."""
    from msgbench.checksum import read_folder
    from msgbench.run.stages import EnvPool, run_cell_job

    root, plan = copy_of
    cache = root / "cache"
    demo_files = read_folder(plan.cells[0].demos.path(cache))

    def blobs(cell):
        return [[job.path(None, cache).read_bytes() for job in skill] for skill in cell.streams]

    def rows(out):
        return [{k: v for k, v in r.items() if k != "wall_time"} for r in out["episodes"]]

    kept, fresh = EnvPool(), EnvPool()
    try:
        run_cell_job(plan.cells[0], demo_files, blobs(plan.cells[0]), pool=kept)
        (envs,) = kept.kept.values()
        after = run_cell_job(plan.cells[1], demo_files, blobs(plan.cells[1]), pool=kept)
        assert list(kept.kept.values()) == [envs]  # the same envs served both cells
        alone = run_cell_job(plan.cells[1], demo_files, blobs(plan.cells[1]), pool=fresh)
    finally:
        kept.close()
        fresh.close()
    assert rows(after) == rows(alone) and len(rows(alone)) == 2


EARLY_STOP_SUITE = f"""extends: {REPO / 'suites' / 'ci.yaml'}
name: stop
methods: [object_frame]
train: {{steps: 60, batch: 64, early_stop: {{patience: 10, check_every: 10, held_out: 1}}}}
eval: {{episodes: 1, max_steps: 8}}
traces: {{episodes: 0}}
"""


def test_early_stopping_streams_wait_for_their_held_out_demos(copy_of):
    """With early_stop, each task records one held-out demo set (from HELD_OUT_SEED, apart
    from the training demos); its streams start once both sets exist, check on it, stop
    at most at their budget, and record where they stopped in the event and checkpoint."""
    from msgbench.data.demos import HELD_OUT_SEED
    from msgbench.policy.checkpoint_header import read_metadata

    root, _ = copy_of
    plan = _plan(root, EARLY_STOP_SUITE)
    held = [j for j in plan.demo_jobs.values() if j.seed == HELD_OUT_SEED]
    assert len(held) == 1 and held[0].n == 1 and all(j.held_out == held[0] for j in plan.stream_jobs.values())
    summary = _run(plan, root)
    assert (summary.done, summary.failed) == (1, 0)
    recorded = _events(plan, root, "demos_recorded")
    assert [e["key"] for e in recorded] == [held[0].key]  # the training demos were in the cache
    trained = _events(plan, root, "stream_trained")
    assert len(trained) == 2
    for e in trained:
        assert e["budget"] == 60 and 10 <= e["best_step"] <= e["steps"] <= 60
        assert e["steps"] == 60 or e["steps"] - e["best_step"] >= 10  # stopped: a patience past the best
        extra = read_metadata(Path(e["path"]))["extra"]
        assert extra["held_out"] == held[0].key and extra["steps"] == e["steps"]


def test_failed_held_out_demos_fail_the_cells_as_a_dependency(copy_of):
    root, _ = copy_of
    plan = _plan(root, EARLY_STOP_SUITE)

    def record(job, threads=1):
        if job.seed != plan.suite.demo_seed:
            raise RuntimeError("no held-out demos today")
        return stages.run_demo_job(job, threads)

    summary = _run(plan, root, Stages(record=record))
    assert (summary.done, summary.failed) == (0, 1) and not _events(plan, root, "stream_trained")
    failed = json.loads(next((root / "results" / "stop" / "cells").glob("*/failed.json")).read_text())
    assert failed["stage"] == "dependency" and "held-out demos" in failed["error"]
    assert "no held-out demos today" in failed["error"]
