"""A report's cells: the finished cells' records kept beside a report, and put back into a
results folder.

``msgbench report --cells`` copies each finished cell's spec, metrics and episodes (about
10 kB a cell; traces stay behind) with their SHA-256 lines into ``<out>/<suite>_cells/<key>/``.
A committed report then carries the evidence behind its tables, and ``msgbench restore``
puts those cells back into ``results/<suite>/cells/`` on any machine: the report reads them
as it reads cells run there, and ``msgbench run`` counts them as done, so a suite that runs
for longer than one machine lasts is finished in parts. A cell's key is its configuration,
not its suite's name, so ``--into`` also gives another suite the cells it shares with the
one that ran them (the same streams, options and scenes): they are not run twice.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Collection
from pathlib import Path

from msgbench.atomic import atomic_folder
from msgbench.checksum import ChecksumError, read_folder, seal, verify_files
from msgbench.results import DONE, cell_dir, cell_status, verify_cell

KEPT = ("spec.json", "metrics.json", "episodes.parquet")  # what a report's numbers are read from


def cells_folder(out_dir: Path, suite: str) -> Path:
    return Path(out_dir) / f"{suite}_cells"


def _write(files: dict[str, bytes], dest: Path) -> None:
    with atomic_folder(dest) as tmp:
        for name, blob in files.items():
            (tmp / name).write_bytes(blob)


def keep_cells(suite_dir: Path, keys: list[str], dest: Path) -> int:
    """Copy the finished cells among ``keys`` from ``suite_dir`` into ``dest/<key>/``, each
    verified first and sealed again over its kept files (the same bytes, so the same
    digests). Returns how many were kept; a cell that is not done is left out.

    Raises:
        ChecksumError: a cell's files differ from its SHA256SUMS.
    """
    kept = 0
    for key in keys:
        if cell_status(suite_dir, key) != DONE:
            continue
        verify_cell(suite_dir, key)
        files = read_folder(cell_dir(suite_dir, key))
        _write(seal({name: files[name] for name in KEPT if name in files}), Path(dest) / key)
        kept += 1
    return kept


@dataclasses.dataclass
class Restored:
    """What ``restore_cells`` did, by suite name: cells copied in, and cells left as they
    were because a finished copy was there already."""

    copied: dict[str, int] = dataclasses.field(default_factory=dict)
    present: dict[str, int] = dataclasses.field(default_factory=dict)
    not_planned: int = 0  # with ``into``: kept cells the suite does not plan, left out


def kept_cell_folders(source: Path) -> list[Path]:
    """The kept cells under ``source``: a report folder, its ``<suite>_cells`` folder or one cell."""
    source = Path(source)
    if (source / "spec.json").is_file():
        return [source]
    return sorted(p.parent for p in source.rglob("spec.json") if (p.parent / "metrics.json").is_file())


def restore_cells(sources: list[Path], results_root: Path,
                  into: tuple[str, Collection[str]] | None = None) -> Restored:
    """Put the kept cells of ``sources`` into ``results_root/<suite>/cells/<key>/``. A cell
    whose folder there is finished already is left alone; a failed, damaged or absent one
    is replaced.

    ``into``: (suite name, its planned keys). Only the kept cells with one of those keys
    are put back, and into that suite's folder, whichever suite ran them; their bytes stay
    as they were, so each still names the suite and command that ran it.

    Raises:
        ChecksumError: a kept cell's files differ from its SHA256SUMS (nothing of that cell
            is copied), or its spec names another key than its folder.
        FileNotFoundError: a source holds no kept cell.
    """
    out = Restored()
    for source in sources:
        folders = kept_cell_folders(source)
        if not folders:
            raise FileNotFoundError(f"{source}: no kept cells (a folder written by `msgbench report --cells`)")
        for folder in folders:
            files = read_folder(folder)
            verify_files(files, folder, "take the cell from the report's commit again (git checkout)")
            spec = json.loads(files["spec.json"])
            if spec.get("key") != folder.name:
                raise ChecksumError(f"{folder / 'spec.json'}: its key {spec.get('key')!r} is not its folder's name")
            if into is not None and folder.name not in into[1]:
                out.not_planned += 1
                continue
            suite = into[0] if into is not None else spec["suite"]
            suite_dir = Path(results_root) / suite
            if cell_status(suite_dir, folder.name) == DONE:
                out.present[suite] = out.present.get(suite, 0) + 1
                continue
            _write(files, cell_dir(suite_dir, folder.name))
            out.copied[suite] = out.copied.get(suite, 0) + 1
    return out
