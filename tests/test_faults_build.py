"""Fault injection into the dataset a build reads (docs/failure-modes.md, cases B*): every
hostile name is refused with one line naming its record, and nothing is written outside --out."""

from __future__ import annotations

import ctypes
import json
import multiprocessing
import os

import numpy as np
import pytest
from fault_helpers import build_args, copy, edit_table, files_under, one_line_error, table, write_source

from cam4docc.cli import main


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return write_source(tmp_path_factory.mktemp("fault_source") / "nuscenes")


def _rename_scene(source, name):
    edit_table(source, "scene", lambda rows: [{**r, "name": name} if r["name"] == "scene-0001" else r for r in rows])
    edit_table(source, "splits", lambda splits: {"train": [name], "val": splits["val"]})


def _rename_split(source, split):
    edit_table(source, "splits", lambda splits: {split: splits["train"], "val": splits["val"]})


def _camera_file(source, name):
    edit_table(source, "sample_data", lambda rows: [
        {**r, "filename": name} if r["token"] == "scene-0001-s0-CAM_FRONT" else r for r in rows])


def _string_occupancy(source, _):
    path = next((source / "occ").rglob("*.npy"))
    np.save(path, np.array([["a", "b", "c", "d"]]))


HOSTILE = {  # case -> (make the source hostile, what the one-line error must say)
    "B1 scene name ../../escaped": (lambda s, t: _rename_scene(s, "../../escaped"), r"scene tok-scene-0001.*'\.\.'"),
    "B2 absolute scene name": (lambda s, t: _rename_scene(s, str(t / "absolute")), r"absolute path"),
    "B3 split name ../../x": (lambda s, t: _rename_split(s, "../../x"), r"split name.*'\.\.'"),
    "B4 camera file ../../x.jpg": (
        lambda s, t: _camera_file(s, "../../../outside.jpg"),
        r"sample scene-0001-s0.*'\.\.'",
    ),
    "B5 splits.json of random bytes": (
        lambda s, t: table(s, "splits").write_bytes(bytes(range(128, 192))),
        r"splits\.json: broken JSON",
    ),
    "B6 a table of random bytes": (
        lambda s, t: table(s, "sample").write_bytes(b"\xff\xfe" + bytes(range(64))),
        r"sample\.json: broken JSON",
    ),
    "B7 occupancy file of strings": (_string_occupancy, r"occupancy file .*\.npy: expected numbers"),
    "H1 a missing camera file": (
        lambda s, t: (s / "samples" / "CAM_BACK" / "scene-0001-s0.jpg").unlink(),
        r"sample scene-0001-s0: missing file .*CAM_BACK",
    ),
    "H2 a zero box quaternion": (
        lambda s, t: edit_table(
            s,
            "sample_annotation",
            lambda rows: [{**r, "rotation": [0, 0, 0, 0]} if i == 0 else r for i, r in enumerate(rows)],
        ),
        r"ann-car1-scene-0001-s0",
    ),
    "H3 a NaN ego pose": (
        lambda s, t: edit_table(
            s,
            "ego_pose",
            lambda rows: [{**r, "translation": [float("nan"), 0, 0]} if i == 0 else r for i, r in enumerate(rows)],
        ),
        r"ego_pose scene-0001-s0-pose-LIDAR_TOP",
    ),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_source_is_refused_in_one_line_and_writes_nothing_outside_out(source, tmp_path, capsys, case):
    make_hostile, pattern = HOSTILE[case]
    hostile = copy(source, tmp_path / "src")
    make_hostile(hostile, tmp_path)
    before = files_under(tmp_path)
    one_line_error(capsys, build_args(hostile, tmp_path / "a" / "b" / "out"), pattern)
    new = {path for path in files_under(tmp_path) - before if not path.startswith("a/b/out")}
    assert new <= {"a", "a/b"}, new  # nothing beside the output folder
    if case.startswith("B7"):  # --skip-bad skips the sequence instead
        assert main(build_args(hostile, tmp_path / "skip", "--skip-bad")) == 0
        assert "expected numbers" in json.dumps(json.loads((tmp_path / "skip" / "build_summary.json").read_text()))


def test_out_that_cannot_be_written_is_one_line(source, tmp_path, capsys):
    """B8 (as root, a read-only folder is writable: a regular file where the folder should be)."""
    (tmp_path / "file").write_text("not a folder")
    one_line_error(capsys, build_args(source, tmp_path / "file" / "out"), r"file")


def test_scene_in_two_splits_warns(source, tmp_path, capsys):
    """B9: the scene is built into one split, and the build says so."""
    both = copy(source, tmp_path / "src")
    edit_table(both, "splits", lambda splits: {"train": splits["train"], "val": splits["val"] + splits["train"]})
    with pytest.warns(UserWarning, match="scene 'scene-0001' is in both 'train' and 'val'"):
        assert main(build_args(both, tmp_path / "out")) == 0


def test_restarted_build_removes_stale_temporary_files(source, tmp_path):
    """B10: a build killed while writing leaves `.NAME.XXXX.tmp`; the next run removes it."""
    stale = tmp_path / "out" / "train" / ".scene-0001_0002.npz.abc123.tmp"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"half a file")
    assert main(build_args(source, tmp_path / "out")) == 0
    assert not stale.exists() and (tmp_path / "out" / "train" / "scene-0001_0002.npz").is_file()


def _death_signal(queue):
    from cam4docc.builder.runner import _die_with_parent

    _die_with_parent()
    signal = ctypes.c_int(0)
    ctypes.CDLL("libc.so.6").prctl(2, ctypes.byref(signal))  # PR_GET_PDEATHSIG
    queue.put(signal.value)


@pytest.mark.skipif(not os.path.exists("/proc/self"), reason="Linux only (prctl)")
def test_build_workers_die_with_the_build():
    """B11: a worker of a SIGKILLed `--workers 2` build gets SIGKILL too instead of writing on."""
    import signal

    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    worker = context.Process(target=_death_signal, args=(queue,))
    worker.start()
    worker.join(10)
    assert queue.get(timeout=5) == signal.SIGKILL


@pytest.mark.parametrize("name", ["scene-0061", "a..b", ".hidden", "scene 0061"])
def test_plain_names_pass(name, tmp_path):
    from cam4docc.io.paths import safe_child, safe_name

    assert safe_name(name, "scene") == name
    assert safe_child(tmp_path, f"samples/{name}", "file") == tmp_path / "samples" / name


@pytest.mark.parametrize("name, problem", [
    ("../x", "'..' component"), ("a/../../x", "'..' component"), ("/etc/x", "absolute path"), ("C:x", "absolute path"),
    ("a\\..\\x", "backslash"), ("a\0b", "NUL"), ("", "empty"), (None, "not text"),
])
def test_hostile_names_are_refused(name, problem, tmp_path):
    from cam4docc.io.paths import UnsafePathError, safe_child, safe_name

    for check in (lambda: safe_name(name, "scene x"), lambda: safe_child(tmp_path, name, "scene x")):
        with pytest.raises(UnsafePathError, match=f"scene x: .*{problem}"):
            check()
    with pytest.raises(UnsafePathError, match="holds a '/'"):
        safe_name("a/b", "scene x")
