"""Results you can trust later, without the simulator: checksums of checkpoints and cells
(damaged bytes are errors that name the file; node-local copies that differ are replaced),
code versions in keys (a bump redoes exactly the dependent work), provenance records, and
the report's marking of tables from several commits."""

import json
import subprocess

import pytest
from typer.testing import CliRunner

from msgbench import versions
from msgbench.atomic import write_file
from msgbench.checksum import SUMS_NAME, ChecksumError, seal, verify_files, verify_folder
from msgbench.cli import app
from msgbench.policy.checkpoint import CheckpointError, load_stream, read_metadata, save_stream
from msgbench.policy.train import build_stream
from msgbench.provenance import PACKAGES, SOURCE, provenance
from msgbench.report.build import write_report
from msgbench.report.tables import Results, command_lines, commit_lines, provenance_warning
from msgbench.results import CORRUPT, DONE, cell_dir, cell_status, collect_table
from msgbench.run.artefacts import local_file, local_folder
from msgbench.run.results import write_cell
from msgbench.suite import load_suite
from msgbench.suite.plan import make_plan
from tests.test_policy_parts import TINY, synthetic_samples

SUITE = """\
name: trust
tasks: [PickCube]
demos: [3]
methods: [object_frame, msg:flow:exponential]
eval: {episodes: 4}
"""


def damage(blob: bytes, at: int, n: int = 4096) -> bytes:
    """``n`` bytes from ``at`` overwritten (inverted), the file's length kept."""
    n = min(n, len(blob) - at)
    return blob[:at] + bytes(b ^ 0xFF for b in blob[at:at + n]) + blob[at + n:]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    samples, *_ = synthetic_samples(n=16)
    model = build_stream(samples, TINY, frame="f", skill=0, task="toy")
    return save_stream(model, tmp_path_factory.mktemp("ckpt") / "s.safetensors")


def _header_end(blob: bytes) -> int:
    return 8 + int.from_bytes(blob[:8], "little")


# ------------------------------------------------------------------ checkpoints
def test_checkpoint_with_4kb_of_weights_overwritten_does_not_load(checkpoint, tmp_path):
    blob = checkpoint.read_bytes()
    start = _header_end(blob)
    assert len(blob) - start > 3 * 4096  # the weights are large enough to hold the damage
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(damage(blob, start + 4096))
    for read in (load_stream, read_metadata):
        with pytest.raises(CheckpointError, match=r"bad\.safetensors: damaged .*SHA-256.*delete .*and rerun"):
            read(bad)
    load_stream(checkpoint)  # the intact file still loads


def test_checkpoint_with_a_changed_metadata_value_does_not_load(checkpoint, tmp_path):
    blob = checkpoint.read_bytes()
    old = b'\\"frame\\": \\"f\\"'
    i = blob.index(old)  # inside the JSON metadata string: the header stays valid JSON
    bad = tmp_path / "meta.safetensors"
    bad.write_bytes(blob[:i] + old.replace(b"f\\", b"g\\") + blob[i + len(old):])
    assert len(bad.read_bytes()) == len(blob)
    with pytest.raises(CheckpointError, match="meta.safetensors: damaged"):
        load_stream(bad)


def test_node_copy_of_a_checkpoint_is_used_only_if_it_is_the_one_sent(checkpoint, tmp_path):
    blob = checkpoint.read_bytes()
    dest = tmp_path / "node" / "s.safetensors"
    assert local_file(blob, dest) == dest and dest.read_bytes() == blob  # absent: written
    write_file(damage(blob, _header_end(blob) + 100), dest)  # damaged in place
    local_file(blob, dest)
    assert dest.read_bytes() == blob
    other = save_stream(build_stream(synthetic_samples(n=16, seed=1)[0], TINY, frame="f", skill=0, task="toy"),
                        tmp_path / "other.safetensors")
    write_file(other.read_bytes(), dest)  # a sound file, but not the one sent
    local_file(blob, dest)
    assert dest.read_bytes() == blob
    before = dest.stat().st_mtime_ns
    local_file(blob, dest)  # the right one: reused, not rewritten
    assert dest.stat().st_mtime_ns == before
    with pytest.raises(ChecksumError, match="copy sent to this worker is damaged"):
        local_file(damage(blob, _header_end(blob)), tmp_path / "node" / "t.safetensors")


def test_node_copy_of_a_folder_is_used_only_if_it_matches(tmp_path):
    files = seal({"a.json": b'{"x": 1}', "sub/b.bin": bytes(range(256)) * 40})
    dest = tmp_path / "node" / "set"
    local_folder(files, dest)
    verify_folder(dest, "")
    (dest / "sub" / "b.bin").write_bytes(damage(files["sub/b.bin"], 10))
    local_folder(files, dest)
    assert (dest / "sub" / "b.bin").read_bytes() == files["sub/b.bin"]
    stale = seal({"a.json": b'{"x": 2}', "sub/b.bin": files["sub/b.bin"]})  # another, sound, version
    local_folder(stale, dest)
    local_folder(files, dest)
    assert (dest / "a.json").read_bytes() == b'{"x": 1}'
    with pytest.raises(ChecksumError, match=r"a\.json: damaged"):
        verify_files({**files, "a.json": b'{"x": 3}'}, dest, "rerun")
    with pytest.raises(ChecksumError, match=f"{SUMS_NAME}: missing"):
        verify_files({"a.json": b"{}"}, dest, "rerun")


# ------------------------------------------------------------------ cells and reports
def _prov(commit: str, dirty: bool, command: str | None = None) -> dict:
    return dict(git=dict(commit=commit, dirty=dirty), packages={}, machine={}, command=command)


@pytest.fixture
def cells(tmp_path):
    path = tmp_path / "trust.yaml"
    path.write_text(SUITE)
    suite = load_suite(path)
    plan = make_plan(suite)
    suite_dir = tmp_path / "results" / "trust"
    for i, cell in enumerate(plan.cells):
        rows = [dict(episode=k, seed=s, success=k < 2, steps=10, wall_time=0.1, skill_timeouts=[])
                for k, s in enumerate(cell.eval_seeds)]
        write_cell(suite_dir, cell, dict(episodes=rows, traces={"episode_000.rrd": b"rrd" * 1000}), 1.0,
                   _prov("a" * 40, False))
    (suite_dir / "suite.json").write_text(json.dumps(suite.model_dump(mode="json")))
    return suite, plan, suite_dir, tmp_path


@pytest.mark.parametrize("name", ["metrics.json", "episodes.parquet", "spec.json", "traces/episode_000.rrd"])
def test_a_damaged_cell_is_corrupt_and_the_report_names_the_file(cells, name):
    suite, plan, suite_dir, root = cells
    cell = plan.cells[1]
    assert cell_status(suite_dir, cell.key) == DONE
    f = cell_dir(suite_dir, cell.key) / name
    blob = f.read_bytes()
    f.write_bytes(damage(blob, len(blob) // 2, 2))
    assert cell_status(suite_dir, cell.key) == CORRUPT
    with pytest.raises(ChecksumError, match=f"{cell.key}/{name}: damaged"):
        Results(plan, suite_dir)
    result = CliRunner().invoke(app, ["report", "trust", "--results", str(root / "results"),
                                      "--out", str(root / "rep")])
    assert result.exit_code == 2
    assert f"{name}: damaged" in result.output and "msgbench run trust" in result.output
    assert "Traceback" not in result.output
    status = CliRunner().invoke(app, ["status", str(root / "trust.yaml"), "--results", str(root / "results")])
    assert "1 corrupt" in status.output


def test_report_names_its_commits_and_marks_mixed_tables(cells):
    suite, plan, suite_dir, root = cells
    r = Results(plan, suite_dir)
    assert commit_lines(r) == ["commit aaaaaaa (2 cells)"] and provenance_warning(r, 3) is None
    result = CliRunner().invoke(app, ["report", "trust", "--results", str(root / "results"),
                                      "--out", str(root / "rep")])
    assert result.exit_code == 0, result.output
    assert "numbers from commit aaaaaaa (2 cells)" in result.output
    rows = [dict(episode=0, seed=10000, success=True, steps=10, wall_time=0.1, skill_timeouts=[])]
    write_cell(suite_dir, plan.cells[0], dict(episodes=rows), 1.0, _prov("b" * 40, True))
    r = Results(plan, suite_dir)
    assert sorted(commit_lines(r)) == ["commit aaaaaaa (1 cell)", "commit bbbbbbb+dirty (1 cell)"]
    md, _ = write_report(suite, suite_dir, root / "rep")
    text = md.read_text()
    assert "- code: commit" in text and "bbbbbbb+dirty" in text
    assert "**Mixed provenance**: this table's cells come from 2 commits and from a dirty tree" in text
    assert "- run by: not recorded for 2 cells" in text


def test_report_names_the_commands_that_ran_its_cells(cells):
    suite, plan, suite_dir, root = cells
    rows = [dict(episode=0, seed=10000, success=True, steps=10, wall_time=0.1, skill_timeouts=[])]
    for cell, cmd in zip(plan.cells, ["msgbench run trust.yaml --seeds 0", "msgbench run trust.yaml"]):
        write_cell(suite_dir, cell, dict(episodes=rows), 1.0, _prov("a" * 40, False, cmd))
    assert command_lines(Results(plan, suite_dir)) == ["`msgbench run trust.yaml` (1 cell)",
                                                       "`msgbench run trust.yaml --seeds 0` (1 cell)"]
    write_cell(suite_dir, plan.cells[1], dict(episodes=rows), 1.0, _prov("a" * 40, False, None))
    assert command_lines(Results(plan, suite_dir)) == ["`msgbench run trust.yaml --seeds 0` (1 cell)",
                                                       "not recorded for 1 cell (run before commands were recorded)"]


# ------------------------------------------------------------------ versions
def _keys(path):
    plan = make_plan(load_suite(path))
    return ({k for k in plan.demo_jobs}, {j.path(None).name for j in plan.stream_jobs.values()},
            {c.key for c in plan.cells})


@pytest.mark.parametrize("bump, redone", [("DEMO_VERSION", {"demos", "streams", "cells"}),
                                          ("TRAIN_VERSION", {"streams", "cells"}),
                                          ("EVAL_VERSION", {"cells"})])
def test_a_version_bump_changes_exactly_the_dependent_keys(tmp_path, monkeypatch, bump, redone):
    path = tmp_path / "s.yaml"
    path.write_text(SUITE)
    before = dict(zip(("demos", "streams", "cells"), _keys(path)))
    monkeypatch.setattr(versions, bump, getattr(versions, bump) + 1)
    after = dict(zip(("demos", "streams", "cells"), _keys(path)))
    for stage in before:
        if stage in redone:
            assert before[stage].isdisjoint(after[stage]), stage  # every key of that stage is new
        else:
            assert before[stage] == after[stage], stage


# ------------------------------------------------------------------ provenance
def test_provenance_names_commit_packages_and_machine():
    p = provenance()
    head = subprocess.run(["git", "-C", str(SOURCE), "rev-parse", "HEAD"], capture_output=True, text=True)
    assert p["git"]["commit"] == head.stdout.strip() and len(p["git"]["commit"]) == 40
    assert isinstance(p["git"]["dirty"], bool)
    assert set(p["packages"]) == {"msgbench", *PACKAGES} and all(p["packages"].values())
    assert p["machine"]["cpu"] and p["machine"]["cores"] >= 1 and "gpu" in p["machine"]
    assert p["code_versions"] == dict(demo=versions.DEMO_VERSION, train=versions.TRAIN_VERSION,
                                      eval=versions.EVAL_VERSION)


def test_a_cell_is_labelled_as_its_plan_names_it_now(cells):
    """A default that changes renames a configuration (its key stays): the table uses
    the plan's label, not the one written when the cell ran."""
    suite, plan, suite_dir, root = cells
    path = cell_dir(suite_dir, plan.cells[0].key) / "metrics.json"
    m = json.loads(path.read_text())
    path.write_text(json.dumps(dict(m, method="an older label")))
    assert set(collect_table(suite_dir, plan, verify=False)["method"]) == {c.method.label() for c in plan.cells}
    assert "an older label" in set(collect_table(suite_dir, None, verify=False)["method"])


def test_report_takes_a_subset_of_the_suite_file(cells):
    suite, plan, suite_dir, root = cells
    args = ["report", str(root / "trust.yaml"), "--results", str(root / "results"), "--out", str(root / "rep")]
    result = CliRunner().invoke(app, [*args, "--episodes", "3"])  # 3 episodes a cell: other cells
    assert result.exit_code == 0, result.output
    assert "cells: 2 (0 done, 0 failed, 2 missing)" in (root / "rep" / "trust.md").read_text()
    result = CliRunner().invoke(app, [*args, "--tasks", "PickCube"])
    assert result.exit_code == 0, result.output
    assert "cells: 2 (2 done, 0 failed, 0 missing)" in (root / "rep" / "trust.md").read_text()
    result = CliRunner().invoke(app, ["report", "--seeds", "0", "--results", str(root / "results")])
    assert result.exit_code == 2 and "need a suite" in result.output
