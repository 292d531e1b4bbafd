"""Shared by the fault-injection tests (tests/test_faults_*.py): a tiny nuScenes folder, its
build, and the check that a command failed with one line naming what is wrong."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

from test_sources_nuscenes import VERSION, moving_car_scene, write_tiny_nuscenes

from cam4docc.cli import main

#: A 51.2 x 51.2 x 4 m label grid (256 x 256 x 20): the tiny world's car stays inside it.
GRID = ["build.grid.lower=[-25.6, -25.6, -2.0]", "build.grid.upper=[25.6, 25.6, 2.0]"]


def write_source(root: Path) -> Path:
    """Two scenes of 7 key frames (one sequence each), scene-0001 in train, scene-0002 in val, with
    nuScenes-Occupancy files under ``root/occ``."""
    return write_tiny_nuscenes(root, {"scene-0001": moving_car_scene(7), "scene-0002": moving_car_scene(7)},
                               occ_root=root / "occ", splits={"train": ["scene-0001"], "val": ["scene-0002"]})


def build_args(source: Path, out: Path, *extra: str) -> list[str]:
    return ["build", "--dataroot", str(source), "--version", VERSION, "--occ-root", str(source / "occ"),
            "--out", str(out), "--no-progress", *GRID, *extra]


def copy(tree: Path, to: Path) -> Path:
    shutil.copytree(tree, to)
    return to


def table(source: Path, name: str) -> Path:
    return source / VERSION / f"{name}.json"


def edit_table(source: Path, name: str, edit) -> None:
    """Rewrite table ``name`` (a list of records, or splits.json's mapping) with ``edit(rows)``."""
    path = table(source, name)
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))


def one_line_error(capsys, argv: list[str], pattern: str) -> str:
    """Run ``cam4docc argv``: it must exit 2 with one stderr line (no traceback) matching ``pattern``."""
    capsys.readouterr()
    code = main(argv)
    err = "\n".join(line for line in capsys.readouterr().err.splitlines() if "%|" not in line).strip()  # not tqdm's bar
    assert code == 2, f"exit {code}: {err}"
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert re.search(pattern, err), err
    return err


def files_under(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*")}
