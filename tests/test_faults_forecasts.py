"""Hostile forecast files and mixed folders (docs/failure-modes.md, cases F*): a zip bomb is
refused with bounded memory, wrong types and counts give one line naming the file and member,
and a folder is scored only as what its writer forecast."""

from __future__ import annotations

import json
import os
import re
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import test_faults_read
from fault_helpers import copy, one_line_error
from test_faults_read import VAL, _rewrite

from cam4docc import io
from cam4docc.cli import main

#: The tiny build and its static oracle's task-1 val forecast (module fixtures, as test_faults_read's).
built, oracle = test_faults_read.built, test_faults_read.oracle
#: The inflated size of the bombs: 3 GiB, as in issue 27 (about 3 MB on disk).
BOMB_BYTES = 3 << 30
#: What reading one may take, all of the process included (importing numpy, numba and cam4docc: ~100 MB).
PEAK_RSS_MB = 200


def _eval(data, pred, task=1, *extra):
    return ["eval", "--data", str(data), "--pred", str(pred), "--task", str(task), "--no-progress", *extra]


# --------------------------------------------------------------------------- zip bombs
def _npy_header(dtype, shape) -> bytes:
    """A version-1.0 ``.npy`` header, as numpy writes it, for an array of ``dtype`` and ``shape``."""
    text = "{'descr': '%s', 'fortran_order': False, 'shape': %r, }" % (np.dtype(dtype).str, tuple(shape))
    text += " " * (-(len(text) + 11) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text.encode("latin1")


def _bomb(head: bytes, zeros: int) -> bytes:
    """Raw deflate data of ``head`` then ``zeros`` zero bytes (a multiple of 4 MiB), made without
    ever holding them: one 4 MiB block of zeros deflated after a full flush is the same bytes each
    time, so it is repeated."""
    chunk = bytes(4 << 20)
    assert zeros % len(chunk) == 0
    deflate = zlib.compressobj(9, zlib.DEFLATED, -15)
    start = deflate.compress(head) + deflate.flush(zlib.Z_FULL_FLUSH)
    block = deflate.compress(chunk) + deflate.flush(zlib.Z_FULL_FLUSH)
    assert deflate.compress(chunk) + deflate.flush(zlib.Z_FULL_FLUSH) == block
    return start + block * (zeros // len(chunk)) + deflate.flush()


def _write_zip(path: Path, members: list[tuple[str, bytes, int, int, int]]) -> None:
    """A zip of ``members`` (name, stored bytes, method 0 stored / 8 deflated, declared inflated
    size, CRC-32), written by hand so that a member can declare any size."""
    data, central = bytearray(), bytearray()
    for name, stored, method, size, crc in members:
        encoded, offset = name.encode(), len(data)
        data += struct.pack("<4sHHHHHIIIHH", b"PK\x03\x04", 20, 0, method, 0, 33, crc, len(stored), size,
                            len(encoded), 0) + encoded + stored
        central += struct.pack("<4sHHHHHHIIIHHHHHII", b"PK\x01\x02", 20, 20, 0, method, 0, 33, crc, len(stored),
                               size, len(encoded), 0, 0, 0, 0, 0, offset) + encoded
    end = struct.pack("<4sHHHHIIH", b"PK\x05\x06", 0, 0, len(members), len(members), len(central), len(data), 0)
    path.write_bytes(bytes(data + central + end))


def _replace_with_bomb(path: Path, member: str, lying: bool = False) -> None:
    """Rewrite the npz ``path`` with ``member`` (e.g. "pred/label") a uint8 array of
    ``BOMB_BYTES`` zeros, deflated; ``lying``: its zip header declares the original member's size
    instead (the CRC-32 of the bomb is not computed: both are refused before any check of it)."""
    with np.load(path) as npz:
        arrays = {key: npz[key] for key in npz.files}
    members = []
    for name, array in arrays.items():
        if name == member:
            head = _npy_header(np.uint8, (BOMB_BYTES,))
            size = len(_npy_header(array.dtype, array.shape)) + array.nbytes if lying else len(head) + BOMB_BYTES
            members.append((f"{name}.npy", _bomb(head, BOMB_BYTES), 8, size, 0))
        else:
            npy = _npy_header(array.dtype, array.shape) + np.ascontiguousarray(array).tobytes()
            members.append((f"{name}.npy", npy, 0, len(npy), zlib.crc32(npy)))
    _write_zip(path, members)


def _read_in_a_process(which: str, folder: Path) -> tuple[str, float]:
    """Read the val sequence's forecast (``which`` "pred") or labels ("gt") of ``folder`` in a fresh
    process that imports only ``cam4docc.io`` (``cam4docc eval`` imports torch: ~800 MB before it
    reads anything): (the LabelFormatError it raised, its peak resident memory in MB)."""
    read = f"io.read_sparse_prediction({str(folder)!r}, {VAL!r})" if which == "pred" else \
        f"io.SequenceLabels({str(folder)!r}, {VAL!r}).sparse_labels(1)"
    # VmHWM: the peak of this process's own memory (ru_maxrss would keep the forked pytest's from before exec)
    script = (f"import re\nfrom cam4docc import io\ntry:\n    {read}\nexcept io.LabelFormatError as error:\n"
              "    print(error)\nprint(re.search(r'VmHWM:\\s*(\\d+) kB', open('/proc/self/status').read())[1])\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert done.returncode == 0, done.stderr
    *message, peak = done.stdout.strip().splitlines()
    return "\n".join(message), int(peak) / 1024


@pytest.mark.parametrize("which, member, lying, pattern", [
    ("pred", "pred/label", False, r"pred/label\.npy: uint8 \(3221225472,\) \(3221225600 bytes declared\), more than "
                                  r"\d+ voxels' uint8 labels take"),  # F1
    ("pred", "pred/label", True, r"pred/label\.npy: inflates past its declared \d+ bytes"),  # F2
    ("gt", "gmo/instance", False, r"gmo/instance\.npy: uint8 \(3221225472,\) .*more than \d+ voxels' int32 "
                                  r"instance ids take"),  # F3
])
def test_zip_bomb_is_refused_with_bounded_memory(built, oracle, tmp_path, capsys, which, member, lying, pattern):
    """F1-F3: a ~3 MB file whose member inflates to 3 GiB (its zip header saying so, or lying)
    is refused before it is inflated: reading it never takes more than ``PEAK_RSS_MB`` of
    resident memory (before: refused after 4.07 GB), and ``eval`` says so in one line."""
    data, pred = copy(built, tmp_path / "built"), copy(oracle, tmp_path / "pred")
    path = data / "val" / f"{VAL}.npz" if which == "gt" else pred / f"{VAL}.npz"
    _replace_with_bomb(path, member, lying)
    assert path.stat().st_size < 8 << 20
    message, peak_mb = _read_in_a_process(which, data if which == "gt" else pred)
    assert re.search(rf"{path.name}: cannot read .*{pattern}", message), message
    assert peak_mb < PEAK_RSS_MB, f"peak resident memory {peak_mb:.0f} MB"
    one_line_error(capsys, _eval(data, pred), rf"{path.name}: cannot read .*{pattern}")  # (safe in this process now)


# --------------------------------------------------------------------------- types and counts
BAD_MEMBERS = {  # case -> (edit the forecast's arrays, what the one line must say)
    "F4 labels of dtype float32": (lambda a: a.update({"pred/label": a["pred/label"].astype(np.float32)}),
                                   r"pred/label\.npy: float32 \(\d+,\) .*more than \d+ voxels' uint8 labels take"),
    "F5 offsets[-1] = 10**12": (lambda a: a["pred/offsets"].__setitem__(-1, 10**12),
                                r"pred: offsets \[0, .*1000000000000\] are not 0 \.\. the voxels"),
    "F6 a .npy header larger than its data": (None, r"pred/label\.npy: its \.npy header declares uint8 \(\d+,\)"),
    "F7 int64 labels of the right size": (lambda a: a.update({"pred/label": a["pred/label"][:len(a["pred/label"]) // 8]
                                                              .astype(np.int64)}), "values for"),
}


def _header_larger_than_data(path: Path) -> None:
    """pred/label's header declares one value more than the member holds (before: numpy's own error)."""
    with np.load(path) as npz:
        arrays = {key: npz[key] for key in npz.files}
    members = []
    for name, array in arrays.items():
        shape = (len(array) + 1,) if name == "pred/label" else array.shape
        npy = _npy_header(array.dtype, shape) + np.ascontiguousarray(array).tobytes()
        members.append((f"{name}.npy", npy, 0, len(npy), zlib.crc32(npy)))
    _write_zip(path, members)


@pytest.mark.parametrize("case", sorted(BAD_MEMBERS))
def test_bad_types_and_counts_are_one_line_naming_file_and_member(built, oracle, tmp_path, capsys, case):
    """F4-F7: before, a TypeError traceback (float32 labels) and "Unable to allocate 7.28 TiB"."""
    pred = copy(oracle, tmp_path / "pred")
    edit, pattern = BAD_MEMBERS[case]
    if edit is None:
        _header_larger_than_data(pred / f"{VAL}.npz")
    else:
        _rewrite(pred / f"{VAL}.npz", edit)
    one_line_error(capsys, _eval(built, pred, 1, "--vpq"), rf"{VAL}\.npz: cannot read prediction: .*{pattern}")


def test_labels_of_another_type_are_named_with_their_type(tmp_path):
    """F4 (a forecast small enough that float32 labels fit the size bound): the type check names them."""
    shape = (4, 4, 4)
    frames = io.SparseFrames.from_frames(shape, [(np.array([1, 5]), {"label": np.array([1, 1], np.uint8)})] * 3)
    io.write_sparse_prediction(tmp_path, "s", frames)
    _rewrite(tmp_path / "s.npz", lambda a: a.update({"pred/label": a["pred/label"].astype(np.float32)}))
    with pytest.raises(io.LabelFormatError, match=r"s\.npz: pred/label is float32 \(6,\), not uint8 \(M = 6 voxels\)"):
        io.read_sparse_prediction(tmp_path, "s")


def test_flow_of_two_components_is_refused_by_the_reader(built, oracle, tmp_path, capsys):
    """F8: flow M x 2: every reader gets the same line from ``io.read_sparse_prediction`` (before:
    ocfnet-star failed without naming the file, viz accepted it)."""
    powerbev = copy(oracle, tmp_path / "powerbev")
    _rewrite(powerbev / f"{VAL}.npz", lambda a: a.update({"pred/flow": a["pred/flow"][:, :2].copy()}))
    pattern = rf"powerbev/{VAL}\.npz: pred/flow is float32 \(\d+, 2\), not float32 M x 3"
    with pytest.raises(io.LabelFormatError, match=pattern):
        io.read_sparse_prediction(powerbev, VAL)
    one_line_error(capsys, ["ocfnet-star", "--ocfnet", str(oracle), "--powerbev", str(powerbev), "--out",
                            str(tmp_path / "star"), "--data", str(built)], pattern)


# --------------------------------------------------------------------------- mixed folders
def test_a_folder_is_scored_only_as_the_task_and_grid_its_writer_forecast(built, tmp_path, capsys):
    """F9: `predict --reference static-oracle --task 1`, then `eval --task 3` (before: exit 0 and
    GSO IoU 0.00). A task-3 forecast still serves task 1 (its GMO is task 1's), as the demo scores it;
    another grid is refused; a writer.json written before these fields is scored as before."""
    task1, task3 = tmp_path / "task1", tmp_path / "task3"
    for task, out in ((1, task1), (3, task3)):
        assert main(["predict", "--reference", "static-oracle", "--task", str(task), "--data", str(built),
                     "--out", str(out)]) == 0
    one_line_error(capsys, _eval(built, task1, 3), r"task1/writer\.json: forecasts of task 1 \(inflated GMO: GMO\), "
                   r"not of task 3 \(.*: GMO, GSO\) as asked; score them with --task 1$")
    one_line_error(capsys, _eval(built, task1, 2), "forecasts of task 1 .*not of task 2")
    assert main(_eval(built, task3, 1)) == 0
    writer = json.loads((task1 / "writer.json").read_text())
    assert writer["classes"] == ["GMO"] and writer["grid"]["voxel_size"] == io.read_index(built).grid.voxel_size
    (task1 / "writer.json").write_text(json.dumps({**writer, "grid": {**writer["grid"], "voxel_size": 0.4}}))
    one_line_error(capsys, _eval(built, task1, 1), r"forecasts on the grid .* at 0\.4 m, the built root's is .* 0\.2 m")
    (task1 / "writer.json").write_text(json.dumps({"method": "reference", "reference": "static-oracle"}))  # older
    assert main(_eval(built, task1, 3)) == 0  # (nothing says what it forecast: scored as asked, as before)


def test_the_same_checkpoint_path_retrained_is_another_writer(built, oracle, tmp_path):
    """F10: a writer is its checkpoint's content, not its path (before: a partial predict of the
    retrained model into the same --out was accepted, two models' files under one writer id)."""
    from cam4docc.engine.predict import checkpoint_writer
    from cam4docc.errors import UserError

    ckpt, grid, out = tmp_path / "last.ckpt", io.read_index(built).grid, tmp_path / "pred"
    ckpt.write_bytes(b"the first model's weights")
    first = checkpoint_writer(ckpt, 1, grid)
    io.predictions.claim_folder(out, first)
    io.write_sparse_prediction(out, VAL, io.read_sparse_prediction(oracle, VAL))
    io.predictions.claim_folder(out, checkpoint_writer(ckpt, 1, grid))  # the same model again: continues
    ckpt.write_bytes(b"the retrained model's weights")
    second = checkpoint_writer(ckpt, 1, grid)
    assert second["checkpoint"] == first["checkpoint"] and second["checkpoint_sha256"] != first["checkpoint_sha256"]
    with pytest.raises(UserError, match=rf"holds forecasts of .*checkpoint_sha256 {first['checkpoint_sha256'][:12]}.*"
                                        rf"not of .*checkpoint_sha256 {second['checkpoint_sha256'][:12]}"):
        io.predictions.claim_folder(out, second)
    assert io.predictions.read_writer(out) == first


class _RunsCode:
    """Pickles as a call of ``os.system``: what a malicious checkpoint holds."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_malicious_checkpoint_is_refused_in_one_line_before_any_write(built, tmp_path, capsys):
    """F11: refused, never executed, in one line without torch's advice that weights_only=False
    "will likely succeed" (before: 3-6 lines of it), and --out untouched (before: writer.json
    was written before the check)."""
    import torch

    marker, ckpt, out = tmp_path / "executed", tmp_path / "evil.ckpt", tmp_path / "pred"
    torch.save({"cam4docc": _RunsCode(marker), "state_dict": {}}, ckpt)
    err = one_line_error(capsys, ["predict", "--ckpt", str(ckpt), "--data", str(built), "--out", str(out)],
                         r"evil\.ckpt: refused: it holds Python objects, not only tensors .*GLOBAL posix\.system")
    assert "weights_only" not in err and "will likely succeed" not in err
    assert not marker.exists() and not out.exists()
