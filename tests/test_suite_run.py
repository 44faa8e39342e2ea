"""A real suite end to end on Ray: kill -9 mid-run and resume, results layout, stream
sharing from the cache records, the report, provenance records, code version bumps, and
a two-node Ray cluster. The driver's other rules (retries, failed dependencies, damaged
caches, interruption) run in this process: tests/test_driver.py."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from msgbench.checksum import verify_folder
from msgbench.policy.flow import STEPS
from msgbench.results import read_events

pytestmark = [pytest.mark.slow, pytest.mark.sim]

REPO = Path(__file__).resolve().parents[1]
MSGBENCH = [sys.executable, "-m", "msgbench.cli"]


def _cache_env(cache: Path) -> dict:
    """The environment of an in-process command (``msgbench_cli``) on this cache."""
    return {"MSGBENCH_CACHE": str(cache)}


def _env(cache: Path) -> dict:
    """The environment of a msgbench or Ray subprocess on this cache."""
    return {**os.environ, **_cache_env(cache), "RAY_USAGE_STATS_ENABLED": "0"}


def _run(args, cache, timeout=600, check=True):
    proc = subprocess.run([*MSGBENCH, *args], cwd=REPO, env=_env(cache), capture_output=True, text=True,
                          timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"msgbench {' '.join(args)} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}")
    return proc


def _kill_group(proc: subprocess.Popen) -> None:
    """Kill -9 the process we started and everything in its session (its local Ray)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(timeout=60)


@pytest.fixture(scope="module")
def ci_run(tmp_path_factory, demo_cache, pick_demos):
    """suites/ci.yaml, killed with SIGKILL once its first cell is written, then rerun to the end.
    Its demos are the session's (``pick_demos``, already in the cache it runs on)."""
    results = tmp_path_factory.mktemp("results")
    suite_dir = results / "ci"
    first = subprocess.Popen([*MSGBENCH, "run", "suites/ci.yaml", "--results", str(results), "--no-progress"],
                             cwd=REPO, env=_env(demo_cache), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             start_new_session=True)
    deadline = time.time() + 420
    try:
        while time.time() < deadline:
            if any(e["event"] == "cell_done" for e in read_events(suite_dir)):
                break
            if first.poll() is not None:
                raise AssertionError(f"the first run ended early:\n{first.stdout.read().decode()}")
            time.sleep(0.5)
        else:
            raise AssertionError("no cell finished within 420 s")
    finally:
        _kill_group(first)
    before = read_events(suite_dir)
    mtimes = {p: p.stat().st_mtime_ns for p in (suite_dir / "cells").rglob("*") if p.is_file()}
    second = _run(["run", "suites/ci.yaml", "--results", str(results)], demo_cache)  # stdout: a pipe
    return dict(results=results, dir=suite_dir, cache=demo_cache, before=before, mtimes=mtimes,
                after=read_events(suite_dir), output=second.stdout)


def _finished(events, kind):
    return {e["key"] for e in events if e["event"] == kind}


def test_resume_after_kill_redoes_nothing_that_finished(ci_run):
    before, after = ci_run["before"], ci_run["after"]
    runs = list(dict.fromkeys(e["run"] for e in after))
    assert len(runs) == 2
    second = [e for e in after if e["run"] == runs[1]]
    done_cells = _finished(before, "cell_done")
    assert done_cells, "the kill came before any cell finished"
    assert done_cells.isdisjoint(_finished(second, "cell_done"))
    assert _finished(before, "stream_trained").isdisjoint(_finished(second, "stream_trained"))
    assert _finished(before, "demos_recorded").isdisjoint(_finished(second, "demos_recorded"))
    for path, mtime in ci_run["mtimes"].items():  # finished files were not rewritten
        assert path.stat().st_mtime_ns == mtime, path
    # and the second run finished the rest
    assert len(_finished(before, "cell_done") | _finished(second, "cell_done")) == 4


def test_a_piped_run_prints_plain_progress_lines(ci_run):
    lines = [line for line in ci_run["output"].splitlines() if line.startswith("[") and " s] " in line]
    assert lines[0].split("] ", 1)[1].startswith("started: demos 0/1, streams 0/")
    assert any("] cells " in line for line in lines)  # one at every finished cell
    assert "finished: demos 1/1" in lines[-1] and "cells 4/4" in lines[-1]
    assert "\x1b[" not in ci_run["output"]


def test_results_layout_and_episodes(ci_run):
    d = ci_run["dir"]
    cells = sorted((d / "cells").iterdir())
    assert len(cells) == 4
    for cell in cells:
        spec = json.loads((cell / "spec.json").read_text())
        metrics = json.loads((cell / "metrics.json").read_text())
        ep = pd.read_parquet(cell / "episodes.parquet")
        assert list(ep["seed"]) == [10000, 10001]  # evaluation seeds, disjoint from demo seeds 0..2
        assert ep["success"].dtype == bool and (ep["steps"] <= 24).all() and (ep["steps"] > 0).all()
        assert metrics["successes"] == int(ep["success"].sum()) and metrics["episodes"] == 2
        assert metrics["ci95"][0] <= metrics["success"] <= metrics["ci95"][1]
        assert spec["key"] == cell.name == metrics["key"]
        assert len(list((cell / "traces").glob("*.rrd"))) == 1  # the suite traces the first episode
        verify_folder(cell, "")  # SHA256SUMS lists every file, traces included
        assert {"metrics.json", "episodes.parquet", "spec.json"} <= set(
            line.split("  ", 1)[1] for line in (cell / "SHA256SUMS").read_text().splitlines())
    table = pd.read_parquet(d / "table.parquet")
    assert len(table) == 4 and set(table["status"]) == {"done"}
    assert set(table["method"]) == {"object_frame", "msg:ensemble:exponential", "msg:flow:logvar_2d",
                                    "msg:ensemble:particle_2d+K=4"}


def test_each_stream_trained_once_and_shared(ci_run):
    events = ci_run["after"]
    trained = [e["key"] for e in events if e["event"] == "stream_trained"]
    cached = {e["key"] for e in events if e["event"] == "stream_cached"}
    assert len(trained) == len(set(trained)) == 4  # PickCube's 4 MSG streams, each trained once
    used = {}
    for cell in (ci_run["dir"] / "cells").iterdir():
        for skill in json.loads((cell / "metrics.json").read_text())["streams"]:
            for key in skill:
                used[key] = used.get(key, 0) + 1
    assert set(used) == set(trained)
    assert sum(used.values()) == 2 + 3 * 4  # object_frame uses 2, each MSG method all 4
    # the resumed run reused what the killed one trained (a stream still training at the
    # kill is trained, from its saved state, by the resumed run)
    assert _finished(ci_run["before"], "stream_trained") <= cached
    paths = {e["path"] for e in events if e["event"] == "stream_trained"}
    assert all(Path(p).is_file() and str(ci_run["cache"]) in p for p in paths)


def test_the_run_refreshes_the_measured_rates_and_validate_estimates(ci_run, tmp_path, msgbench_cli):
    rates = json.loads((ci_run["cache"] / "rates.json").read_text())
    assert rates["env_steps_per_s"]["PickCube"] > 0 and 0 < rates["steps_per_episode"]["PickCube"] <= 24
    assert rates["episode_other_s"]["PickCube"] > 0  # the cell's job beside its env steps and calls
    assert rates["train_step_s"]["net32x64 h16 batch64"] > 0
    # the demos were in the cache, so neither run recorded them (tests/test_floor.py measures demo_s)
    assert not any(e["event"] == "demos_recorded" for e in ci_run["before"] + ci_run["after"])
    n = STEPS  # the ci suite's methods integrate the default Euler steps
    assert set(rates["policy"]) == {f"single ode{n} net32x64", f"ensemble K1 ode{n} net32x64",
                                    f"flow K1 ode{n} net32x64", f"ensemble K4 ode{n} net32x64"}
    assert all(set(t) == {"2"} for t in rates["policy"].values())  # a cell's 2 episodes ran as one batch
    # a fresh results folder: every cell to run, each rate measured, nothing named missing
    proc = msgbench_cli("validate", "suites/ci.yaml", "--results", tmp_path, "--json", "--workers", 1,
                        env=_cache_env(ci_run["cache"]))
    assert proc.exit_code == 0, proc.output
    out = json.loads(proc.stdout)
    assert out["not_measured"] == [] and out["estimate_s"] > 0


def _check_provenance(p):
    assert len(p["git"]["commit"]) == 40 and isinstance(p["git"]["dirty"], bool)
    for name in ("msgbench", "torch", "mani-skill", "sapien", "numpy"):
        assert p["packages"][name], name
    assert p["machine"]["cpu"] and p["machine"]["cores"] >= 1 and "gpu" in p["machine"]
    assert set(p["code_versions"]) == {"demo", "train", "eval"}


def test_provenance_in_suite_json_and_metrics(ci_run):
    d = ci_run["dir"]
    prov = json.loads((d / "suite.json").read_text())["provenance"]
    _check_provenance(prov)
    run = prov["run"]
    assert run["seconds"] > 0 and run["finished"] > run["started"] and run["id"] == ci_run["after"][-1]["run"]
    assert run["checksum_seconds"]["driver"] > 0 and run["checksum_seconds"]["workers"] > 0  # measured
    for cell in (d / "cells").iterdir():
        p = json.loads((cell / "metrics.json").read_text())["provenance"]
        _check_provenance(p)
        assert p["worker"]["machine"]["cpu"] and p["worker"]["packages"]["torch"]  # where the episodes ran
        assert len(p["worker"]["git"]["commit"]) == 40  # and on what code
        assert p["command"] == "msgbench run suites/ci.yaml"  # and which command chose it
        wall = p["wall"]
        assert wall["finished"] > wall["started"] and 0 < wall["eval_seconds"] <= wall["waited"] + 1
        assert wall["attempts"] == 1


@pytest.mark.parametrize("bump, redo", [("EVAL_VERSION", dict(cells_done=0, streams_to_train=0, demos_to_record=0)),
                                        ("TRAIN_VERSION", dict(cells_done=0, streams_to_train=4, demos_to_record=0)),
                                        ("DEMO_VERSION", dict(cells_done=0, streams_to_train=4, demos_to_record=1))])
def test_a_version_bump_redoes_exactly_the_dependent_work(ci_run, monkeypatch, bump, redo):
    """What a run would redo, read from the finished run's real cache and results by the
    checks the runner makes: a bumped stage and everything downstream of it, nothing else."""
    from msgbench import versions
    from msgbench.run.status import work_left
    from msgbench.suite import load_suite

    suite = load_suite(REPO / "suites" / "ci.yaml")
    before = work_left(suite, ci_run["dir"], ci_run["cache"])
    assert {k: v for k, v in before.items() if k != "estimate"} == dict(
        cells=4, cells_done=4, streams=4, streams_to_train=0, demos_to_record=0, episodes=0)
    monkeypatch.setattr(versions, bump, getattr(versions, bump) + 1)
    left = work_left(suite, ci_run["dir"], ci_run["cache"])
    assert {k: left[k] for k in redo} == redo and left["episodes"] == 8


def test_status_reads_the_files(ci_run, msgbench_cli):
    proc = msgbench_cli("status", "suites/ci.yaml", "--results", ci_run["results"], env=_cache_env(ci_run["cache"]))
    assert proc.exit_code == 0 and "4 done, 0 failed, 0 to run" in proc.stdout


def test_report_structure(ci_run, tmp_path, msgbench_cli):
    proc = msgbench_cli("report", "ci", "--results", ci_run["results"], "--out", tmp_path,
                        env=_cache_env(ci_run["cache"]))
    assert proc.exit_code == 0, proc.output
    md, html = (tmp_path / "ci.md").read_text(), (tmp_path / "ci.html").read_text()
    assert str(tmp_path / "ci.md") in proc.stdout
    for section in ("## Run", "## Methods x tasks (3 demos)", "## Composer x weighting",
                    "## Stream weights vs progress"):
        assert section in md
    for label in ("object_frame", "msg:ensemble:exponential", "msg:flow:logvar_2d"):
        assert f"| {label} |" in md
    assert "(n=2)" in md and "8 episodes in all" in md
    assert (tmp_path / "ci_files" / "success_3.png").stat().st_size > 5000
    assert (tmp_path / "ci_files" / "weights_PickCube.png").is_file()
    assert html.count("data:image/png;base64,") >= 2 and "<table>" in html
    assert 'src="http' not in html  # self-contained


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ray_node(args: list[str], env: dict) -> subprocess.Popen:
    """``ray start --block`` with ``args``: a Ray node in a session of its own, ended by
    ``_stop_node``."""
    ray_bin = Path(sys.executable).parent / "ray"
    return subprocess.Popen([str(ray_bin), "start", "--block", "--node-ip-address=127.0.0.1", "--num-cpus=1",
                             "--disable-usage-stats", *args], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)


def _wait_for_cpus(port: int, n: int, env: dict, deadline: float) -> None:
    """Until the cluster's resources count ``n`` CPUs (``ray status``): a started node shows
    there some seconds later, and a run that starts before plans without it."""
    ray_bin = Path(sys.executable).parent / "ray"
    while True:
        out = subprocess.run([str(ray_bin), "status", f"--address=127.0.0.1:{port}"], env=env,
                             capture_output=True, text=True, timeout=60).stdout
        if f"/{n}.0 CPU" in out:
            return
        assert time.time() < deadline, f"the cluster never counted {n} CPUs:\n{out}"
        time.sleep(1)


def _stop_node(node: subprocess.Popen) -> None:
    """SIGTERM to ``ray start`` alone, as ``ray stop`` does: it ends its node's processes in
    about a second (the whole session signalled at once takes about 30 s), then kill
    whatever of that session is left."""
    try:
        node.send_signal(signal.SIGTERM)
        node.wait(timeout=60)
    finally:
        _kill_group(node)


def test_a_two_node_cluster_trains_each_stream_once_and_matches_the_local_run(ci_run, tmp_path):
    """A head and a second node (`ray start --head`, `ray start --address`), each with a
    node-local cache of its own, and the ci suite run on them with --address from a cache
    holding only its demos: each stream is trained once, the artefacts reach the second
    node's cache verified, and every cell's episodes equal the local run's. (With the MSG
    ensemble cell alone, its four streams all ran on the head, one after another, on an
    idle machine: the whole suite gives Ray jobs enough to spread.)"""
    import shutil

    port = _free_port()
    cache = tmp_path / "cache"
    shutil.copytree(ci_run["cache"] / "demos", cache / "demos")
    nodes = [tmp_path / "node-head", tmp_path / "node-2"]
    env = lambda node: {**_env(cache), "MSGBENCH_NODE_CACHE": str(node)}  # noqa: E731
    head = _ray_node(["--head", f"--port={port}", "--include-dashboard=false"], env(nodes[0]))
    second = None
    try:
        deadline = time.time() + 90
        while True:  # the second node joins once the head accepts nodes
            second = _ray_node([f"--address=127.0.0.1:{port}"], env(nodes[1]))
            time.sleep(5)
            if second.poll() is None or time.time() > deadline:
                break
        assert second.poll() is None, second.stdout.read().decode()
        _wait_for_cpus(port, 2, env(nodes[0]), deadline=time.time() + 90)
        results = tmp_path / "results"
        proc = _run(["run", "suites/ci.yaml", "--results", str(results), "--no-progress",
                     "--address", f"127.0.0.1:{port}"], cache, timeout=600)
    finally:
        for node in (second, head):
            if node is not None:
                _stop_node(node)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    events = read_events(results / "ci")
    assert next(e for e in events if e["event"] == "run_start")["address"] == f"127.0.0.1:{port}"
    trained = [e["key"] for e in events if e["event"] == "stream_trained"]
    assert len(trained) == len(set(trained)) == 4 and not any(e["event"] == "retry" for e in events)
    # the second node ran work: its node cache holds the demo set and streams sent to it, verified
    demos = list((nodes[1] / "demos").glob("*/*"))
    assert demos, "no job ran on the second node"
    for folder in demos:
        verify_folder(folder, "")
    for stream in (nodes[1] / "streams").rglob("*.safetensors"):
        assert stream.read_bytes() == (cache / stream.relative_to(nodes[1])).read_bytes()
    # the same episodes as the local run's cell of that method
    local = pd.read_parquet(ci_run["dir"] / "table.parquet").set_index("key")
    remote = pd.read_parquet(results / "ci" / "table.parquet").set_index("key")
    assert set(remote.index) == set(local.index) and set(remote["status"]) == {"done"}
    for key in remote.index:
        a = pd.read_parquet(ci_run["dir"] / "cells" / key / "episodes.parquet").drop(columns="wall_time")
        b = pd.read_parquet(results / "ci" / "cells" / key / "episodes.parquet").drop(columns="wall_time")
        pd.testing.assert_frame_equal(a, b)


def _overwrite(path: Path, n: int = 4096) -> None:
    """``n`` bytes in the middle of the file inverted, its length kept."""
    blob = path.read_bytes()
    at = max(0, len(blob) // 2 - n // 2)
    n = min(n, len(blob) - at)
    path.write_bytes(blob[:at] + bytes(b ^ 0xFF for b in blob[at:at + n]) + blob[at + n:])


def test_view_verifies_the_traces(ci_run, tmp_path):
    import shutil

    from typer.testing import CliRunner

    from msgbench.cli import _verify_traces, app
    from msgbench.viz.trace import find_traces

    src = next(c for c in (ci_run["dir"] / "cells").iterdir())
    cell = tmp_path / "cells" / src.name
    shutil.copytree(src, cell)
    _verify_traces(find_traces(cell))  # sound: no error
    npz = next((cell / "traces").glob("*.npz"))
    _overwrite(npz, 64)
    result = CliRunner().invoke(app, ["view", str(cell), "--port", "0"])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert f"{npz.name}: damaged" in result.output
