"""A report's kept cells (``msgbench report --cells``) put back into a results folder
(``msgbench restore``): the same tables from them, finished cells never overwritten, and
damaged copies refused by name. The cells are written through the runner's own writer."""

import json
import textwrap

import pandas as pd
import pytest

from msgbench.archive import keep_cells, restore_cells
from msgbench.checksum import ChecksumError
from msgbench.report.tables import Results, main_table
from msgbench.results import DONE, cell_dir, cell_status
from msgbench.run.results import write_cell, write_failure
from msgbench.suite import load_suite
from msgbench.suite.plan import make_plan

SUITE = """\
name: kept
tasks: [PickCube]
demos: [5]
seeds: [0, 1]
methods: [object_frame, msg:flow:exponential]
eval: {episodes: 4}
"""


@pytest.fixture
def run(tmp_path):
    """A results folder of the suite: three cells done (each with a trace), one failed."""
    path = tmp_path / "kept.yaml"
    path.write_text(textwrap.dedent(SUITE))
    plan = make_plan(load_suite(path))
    suite_dir = tmp_path / "results" / "kept"
    for i, cell in enumerate(plan.cells):
        if i == 3:
            write_failure(suite_dir, cell, "evaluate", "ValueError: a real error")
            continue
        rows = [dict(episode=k, seed=s, success=k <= i, success_at_end=k < i, steps=50, wall_time=1.0)
                for k, s in enumerate(cell.eval_seeds)]
        write_cell(suite_dir, cell, dict(episodes=rows, traces={"episode_0.rrd": b"rerun bytes"}), 10.0)
    return plan, suite_dir, tmp_path


def test_kept_cells_restore_to_the_same_tables(run):
    plan, suite_dir, tmp = run
    keys = [c.key for c in plan.cells]
    assert keep_cells(suite_dir, keys, tmp / "report" / "kept_cells") == 3  # the failed cell is not kept
    kept = sorted(p.name for p in (tmp / "report" / "kept_cells").iterdir())
    assert kept == sorted(keys[:3])
    assert {p.name for p in (tmp / "report" / "kept_cells" / keys[0]).iterdir()} == {
        "spec.json", "metrics.json", "episodes.parquet", "SHA256SUMS"}  # no traces
    done = restore_cells([tmp / "report"], tmp / "elsewhere")
    assert done.copied == {"kept": 3} and done.present == {}
    back = tmp / "elsewhere" / "kept"
    assert all(cell_status(back, k) == DONE for k in keys[:3]) and cell_status(back, keys[3]) != DONE
    for key in keys[:3]:  # the numbers' files are the run's own bytes
        for name in ("spec.json", "metrics.json", "episodes.parquet"):
            assert (cell_dir(back, key) / name).read_bytes() == (cell_dir(suite_dir, key) / name).read_bytes()
    ran, restored = Results(plan, suite_dir), Results(plan, back)
    cols = ["key", "status", "successes", "success_at_end"]
    done_rows = ran.table[ran.table["status"] == DONE][cols].reset_index(drop=True)
    pd.testing.assert_frame_equal(done_rows, restored.table[restored.table["status"] == DONE][cols]
                                  .reset_index(drop=True))
    pd.testing.assert_frame_equal(main_table(restored, 5), main_table(ran, 5))  # failed and missing: both marked
    first = plan.cells[0]  # cell i won its first i + 1 episodes of 4
    s = restored.stat(first.method.label(), ["PickCube"], 5)
    assert s.episodes == 4 * sum(c.method.label() == first.method.label() for c in plan.cells[:3])

def test_restore_keeps_finished_cells_and_replaces_failed_ones(run):
    plan, suite_dir, tmp = run
    keys = [c.key for c in plan.cells]
    keep_cells(suite_dir, keys, tmp / "kept")
    other = tmp / "other"
    write_failure(other / "kept", plan.cells[0], "evaluate", "an earlier failure")
    rows = [dict(episode=0, seed=plan.cells[1].eval_seeds[0], success=False, steps=9, wall_time=1.0)]
    write_cell(other / "kept", plan.cells[1], dict(episodes=rows), 1.0)  # a finished cell of its own
    done = restore_cells([tmp / "kept"], other)
    assert done.copied == {"kept": 2} and done.present == {"kept": 1}
    assert cell_status(other / "kept", keys[0]) == DONE  # the failure was replaced
    assert json.loads((cell_dir(other / "kept", keys[1]) / "metrics.json").read_text())["episodes"] == 1
    again = restore_cells([tmp / "kept"], other)
    assert again.copied == {} and again.present == {"kept": 3}


def test_a_damaged_kept_cell_is_refused_by_name(run):
    plan, suite_dir, tmp = run
    keys = [c.key for c in plan.cells]
    keep_cells(suite_dir, keys[:1], tmp / "kept")
    target = tmp / "kept" / keys[0] / "episodes.parquet"
    target.write_bytes(target.read_bytes()[:-3])
    with pytest.raises(ChecksumError, match=rf"{target}: damaged"):
        restore_cells([tmp / "kept"], tmp / "other")
    assert not (tmp / "other" / "kept" / "cells" / keys[0]).exists()
    with pytest.raises(FileNotFoundError, match="no kept cells"):
        restore_cells([tmp / "nothing"], tmp / "other")


def test_report_cells_and_restore_on_the_command_line(run, msgbench_cli):
    plan, suite_dir, tmp = run
    out = msgbench_cli("report", str(tmp / "kept.yaml"), "--results", str(tmp / "results"), "--out",
                       str(tmp / "report"), "--cells")
    assert out.exit_code == 0, out.output
    assert f"{tmp / 'report' / 'kept_cells'}: 3 finished cells kept" in out.stdout
    back = msgbench_cli("restore", str(tmp / "report"), "--results", str(tmp / "fresh"))
    assert back.exit_code == 0, back.output
    assert f"{tmp / 'fresh' / 'kept'}: 3 cells restored, 0 already there" in back.stdout
    status = msgbench_cli("status", str(tmp / "kept.yaml"), "--results", str(tmp / "fresh"))
    assert "3 done, 0 failed, 1 to run (of 4 cells)" in status.stdout, status.stdout
    (tmp / "report" / "kept_cells" / plan.cells[0].key / "SHA256SUMS").unlink()
    bad = msgbench_cli("restore", str(tmp / "report"), "--results", str(tmp / "fresh2"))
    assert bad.exit_code == 2 and "SHA256SUMS: missing" in bad.stderr


def test_restore_into_a_sibling_suite_takes_only_the_cells_it_plans(run, msgbench_cli):
    plan, suite_dir, tmp = run
    keep_cells(suite_dir, [c.key for c in plan.cells], tmp / "report" / "kept_cells")
    sibling = tmp / "sibling.yaml"  # another name, seeds 1 and 2: it shares the seed-1 cells
    sibling.write_text(textwrap.dedent(SUITE).replace("name: kept", "name: sibling").replace("[0, 1]", "[1, 2]"))
    planned = {c.key for c in make_plan(load_suite(sibling)).cells}
    kept = {p.name for p in (tmp / "report" / "kept_cells").iterdir()}
    shared = kept & planned
    assert shared and kept - planned  # the fixture has both kinds
    out = msgbench_cli("restore", str(tmp / "report"), "--results", str(tmp / "fresh"), "--into", str(sibling))
    assert out.exit_code == 0, out.output
    assert f"{tmp / 'fresh' / 'sibling'}: {len(shared)} cells restored, 0 already there" in out.stdout
    assert f"{len(kept - planned)} kept cells left out: sibling does not plan them" in out.stdout
    assert not (tmp / "fresh" / "kept").exists()
    back = tmp / "fresh" / "sibling"
    for key in shared:  # the run's own bytes: the cell still names the suite that ran it
        ran = (cell_dir(suite_dir, key) / "metrics.json").read_bytes()
        assert (cell_dir(back, key) / "metrics.json").read_bytes() == ran
    table = Results(make_plan(load_suite(sibling)), back).table
    assert set(table[table["status"] == DONE]["key"]) == shared
