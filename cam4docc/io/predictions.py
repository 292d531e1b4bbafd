"""Forecasts of users' models (and ours), in the format ``cam4docc eval`` reads.

Layout (``docs/format.md``)::

    PRED/<sequence_id>.npz   occupancy (+ instances, + flow) of t = 0..Nf, sparse, compressed

Only voxels whose class is not FREE are stored, with payloads ``label`` (uint8 task class
ids), ``instance`` (int32, when given) and ``flow`` (float32 x 3 metres, when given).

``PRED/writer.json`` records who wrote the folder (``claim_folder``): the method, what identifies
its model by content (a checkpoint's SHA-256, a reference's name and options), and what the
forecasts are (task, classes, grid: ``forecast_fields``); every file written after it carries
that writer's id, so that a folder mixed from two writers is refused (``check_one_writer``)
instead of scored, and ``cam4docc eval`` refuses a folder of another task or grid.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from cam4docc.errors import UserError, damaged_file_errors
from cam4docc.geometry import VoxelGrid
from cam4docc.io.atomic import atomic_path, atomic_write_json, write_npz_deterministic
from cam4docc.io.labels import FREE, GMO, GSO, IGNORE, LabelFormatError
from cam4docc.io.npz import read_npz
from cam4docc.io.paths import safe_name
from cam4docc.io.sparse import MemberLimit, SparseFrames
from cam4docc.tasks import EIGHT_GSO, check_gmo_classes, get_task

WRITER_FILE = "writer.json"
#: The class ids a forecast may list, per ``gmo_classes`` of its writer (``writer.json``): GMO 1 and
#: GSO 2, or the eight GMO categories 1..8 and GSO 9 (``tasks.LABEL_CLASSES``).
FORECAST_CLASSES = {"one": (GMO, GSO), "eight": tuple(range(1, EIGHT_GSO + 1))}
#: uint8 label -> a class a forecast may list?, per ``gmo_classes``
_FORECAST_CLASS = {mode: np.isin(np.arange(256), ids) for mode, ids in FORECAST_CLASSES.items()}


def write_prediction(
    pred_dir: str | os.PathLike,
    sequence_id: str,
    occupancy: np.ndarray,
    instances: np.ndarray | None = None,
    flow: np.ndarray | None = None,
) -> Path:
    """Store one sequence's forecast.

    occupancy: uint8 (Nf + 1) x X x Y x Z of the task's class ids (0 free/other, 1 GMO, 2 GSO; or,
    for a writer of eight GMO classes (``forecast_fields``), 1..8 the categories and 9 GSO).
    instances: optional int (Nf + 1) x X x Y x Z instance ids (0 = none).
    flow: optional float (Nf + 1) x 3 x X x Y x Z, 3D backward centripetal flow in metres.
    """
    occupancy = np.asarray(occupancy)
    if occupancy.ndim != 4:
        raise ValueError(f"{sequence_id}: occupancy must be (Nf+1) x X x Y x Z, got shape {occupancy.shape}")
    if np.any(occupancy == IGNORE):
        raise ValueError(f"{sequence_id}: occupancy may not contain the ignore label {IGNORE}")
    frames = []
    flat_occupancy = occupancy.reshape(occupancy.shape[0], -1)
    for t in range(occupancy.shape[0]):
        index = np.flatnonzero(flat_occupancy[t] != FREE)
        values = {"label": flat_occupancy[t, index].astype(np.uint8)}
        if instances is not None:
            values["instance"] = (
                _check(instances, occupancy.shape, "instances", sequence_id)[t].reshape(-1)[index].astype(np.int32)
            )
        if flow is not None:
            frame_flow = _check(flow, (occupancy.shape[0], 3) + occupancy.shape[1:], "flow", sequence_id)[t]
            values["flow"] = frame_flow.reshape(3, -1)[:, index].T.astype(np.float32)
        frames.append((index, values))
    return write_sparse_prediction(pred_dir, sequence_id, SparseFrames.from_frames(occupancy.shape[1:], frames))


def write_sparse_prediction(pred_dir: str | os.PathLike, sequence_id: str, prediction: SparseFrames) -> Path:
    """Store a forecast already in sparse form (no dense (Nf+1) x 3 x X x Y x Z flow needed).

    prediction: SparseFrames over the full grid with payload ``label`` (uint8, no FREE or
    IGNORE voxels listed) and optionally ``instance`` (int32) and ``flow`` (float32 M x 3, metres).
    """
    if "label" not in prediction.values:
        raise ValueError(f"{sequence_id}: a sparse prediction needs the payload 'label'")
    label = prediction.values["label"]
    if np.any(label == IGNORE) or np.any(label == FREE):
        raise ValueError(f"{sequence_id}: list only occupied voxels (no {FREE} or ignore label {IGNORE})")
    writer = read_writer(pred_dir)
    mode = writer_gmo_classes(writer)
    _check_labels(prediction_path(pred_dir, sequence_id), label, mode, ValueError)
    values = {"label": label.astype(np.uint8)}
    if "instance" in prediction.values:
        ids = prediction.values["instance"].astype(np.int32)
        # ids that fit in two bytes are stored in two (half the bytes to inflate when read)
        values["instance"] = ids.astype(np.uint16) if not len(ids) or 0 <= ids.min() <= ids.max() < 1 << 16 else ids
    if "flow" in prediction.values:
        values["flow"] = prediction.values["flow"].astype(np.float32).reshape(-1, 3)
        if not np.all(np.isfinite(values["flow"])):
            raise ValueError(f"{sequence_id}: {int(np.sum(~np.isfinite(values['flow']).all(1)))} voxels with a "
                             "non-finite flow")
    sparse = SparseFrames(prediction.shape, prediction.offsets, prediction.index, values)
    path = prediction_path(pred_dir, sequence_id)
    stamp = {"writer": np.asarray(writer_id(writer))} if writer else {}
    with atomic_path(path) as tmp:
        arrays = {"shape": np.asarray(prediction.shape, np.int64), **stamp, **sparse.encode("pred")}
        write_npz_deterministic(tmp, arrays)
    return path


def _check(array: np.ndarray, shape: tuple, name: str, sequence_id: str) -> np.ndarray:
    array = np.asarray(array)
    if array.shape != tuple(shape):
        raise ValueError(f"{sequence_id}: {name} must have shape {tuple(shape)}, got {array.shape}")
    return array


def prediction_path(pred_dir: str | os.PathLike, sequence_id: str) -> Path:
    return Path(pred_dir) / f"{safe_name(sequence_id, 'sequence id')}.npz"


def read_sparse_prediction(pred_dir: str | os.PathLike, sequence_id: str,
                           payloads: tuple[str, ...] | None = None, index_dtype=np.int64,
                           writable: bool = True, grid_shape: tuple[int, int, int] | None = None,
                           num_frames: int | None = None, gmo_classes: str | None = None) -> SparseFrames:
    """A stored forecast as SparseFrames (payloads ``label``, maybe ``instance``, ``flow``);
    ``payloads``: only these are read (``label`` always), None = all; ``index_dtype``: int64,
    or int32 for a reader that takes them (``metrics.counts``: half the bytes to pass over);
    ``writable`` False: the payloads are read-only views of the inflated bytes (one copy less).
    ``grid_shape`` (X, Y, Z) / ``num_frames``: what the caller expects, checked before any voxel
    is read. ``gmo_classes``: the class ids the labels may be (``FORECAST_CLASSES``); None: as the
    folder's ``writer.json`` says (``writer_gmo_classes``). Every member is bounded by the grid
    and the voxel count before it is inflated (``_ForecastLimit``); LabelFormatError naming
    the file and the member otherwise."""
    path = prediction_path(pred_dir, sequence_id)
    if not path.is_file():
        raise LabelFormatError(f"sequence {sequence_id!r}: no prediction file {path}")
    members = None if payloads is None else \
        {"shape", *(f"pred/{name}" for name in ("offsets", "first", "gaps", "delta", "label", *payloads))}
    try:
        arrays = read_npz(path, _is_forecast_member if members is None else members.__contains__,  # only these
                          writable,  # inflated
                          limit=_ForecastLimit(grid_shape, num_frames), first=_READ_FIRST)
        sparse = SparseFrames.decode(arrays, "pred", _grid_shape(arrays, grid_shape), index_dtype)
    except damaged_file_errors() as error:
        what = f"no array {error}" if isinstance(error, KeyError) else f"{type(error).__name__}: {error}"
        raise LabelFormatError(f"{path}: cannot read prediction: {what}") from error
    if "label" not in sparse.values:
        raise LabelFormatError(f"{path}: cannot read prediction: no array 'pred/label'")
    _check_payload_types(path, sparse)
    mode = writer_gmo_classes(read_writer(pred_dir)) if gmo_classes is None else check_gmo_classes(gmo_classes)
    _check_labels(path, sparse.values["label"], mode, LabelFormatError)
    if "flow" in sparse.values and not np.all(np.isfinite(sparse.values["flow"])):
        count = int(np.sum(~np.isfinite(sparse.values["flow"]).all(axis=-1)))
        raise LabelFormatError(f"{path}: {count} voxels with a non-finite flow")
    return sparse


#: The members a forecast's others are bounded by: its grid, then its frames' voxel counts.
_READ_FIRST = ("shape", "pred/offsets")
#: Grids a forecast may declare (Cam4DOcc's has 10.5 M voxels); ``grid_shape`` bounds it tighter.
MAX_GRID_VOXELS = 1 << 31


def _grid_shape(arrays: dict[str, np.ndarray], expected: tuple[int, int, int] | None) -> tuple[int, int, int]:
    """The forecast's grid (X, Y, Z) from its ``shape`` member; ValueError unless that is three
    positive integers of at most ``MAX_GRID_VOXELS`` voxels, and ``expected`` when given."""
    stored = arrays["shape"]
    shape = tuple(stored.tolist()) if stored.dtype.kind in "iu" and stored.shape == (3,) else None
    if shape is None or min(shape) < 1 or shape[0] * shape[1] * shape[2] > MAX_GRID_VOXELS:
        raise ValueError(f"shape: {stored.dtype} {stored.tolist()} is not a grid (X, Y, Z) of at most "
                         f"{MAX_GRID_VOXELS} voxels")
    if expected is not None and shape != tuple(expected):
        raise ValueError(f"shape: a forecast over a {shape} grid, not the {tuple(expected)} expected (the root's)")
    return shape


class _ForecastLimit:
    """``io.npz.Limit`` of one forecast file's members (``read_sparse_prediction``), from the
    members read before them (``_READ_FIRST``): its grid (``_grid_shape``, against ``grid_shape``
    when given) bounds each frame's voxels, the offsets (``num_frames`` + 1 when given) the
    payloads (``io.sparse.MemberLimit``); each is checked once."""

    def __init__(self, grid_shape: tuple[int, int, int] | None, num_frames: int | None):
        self.grid_shape, self.num_frames = grid_shape, num_frames
        self.voxels: MemberLimit | None = None

    def __call__(self, name: str, arrays: dict[str, np.ndarray]) -> tuple[int, str]:
        if name == "shape":
            return 3 * 8, "a grid shape (X, Y, Z)"
        if self.voxels is None:
            if "shape" not in arrays:
                raise ValueError(f"{name}: no array 'shape' (the grid) to bound it")
            self.voxels = MemberLimit("pred", _grid_shape(arrays, self.grid_shape))
        if self.voxels.frames is None and self.num_frames is not None and "pred/offsets" in arrays \
                and len(arrays["pred/offsets"]) != self.num_frames + 1:
            raise ValueError(f"pred/offsets: {len(arrays['pred/offsets']) - 1} frames, not the {self.num_frames} "
                             "(t = 0..Nf) of the ground truth")
        return self.voxels(name, arrays)


def _member_limit_of_writer(name: str, arrays: dict[str, np.ndarray]) -> tuple[int, str]:
    return 4 * 64, "a writer id"  # (16 characters of numpy's 4-byte unicode)


def _is_forecast_member(name: str) -> bool:
    """A member ``read_sparse_prediction`` reads (any other is never inflated)."""
    return name == "shape" or name.startswith("pred/")


def _check_payload_types(path: Path, sparse: SparseFrames) -> None:
    """LabelFormatError naming the file and member unless the payloads are what the format
    stores: ``label`` uint8, ``instance`` integers, ``flow`` float M x 3 (docs/format.md)."""
    count = len(sparse.index)
    expected = {"label": ("u", 1, (count,), "uint8"), "instance": ("iu", 4, (count,), "int32 or uint16"),
                "flow": ("f", 8, (count, 3), "float32 M x 3")}
    for name, (kinds, itemsize, shape, what) in expected.items():
        value = sparse.values.get(name)
        if value is not None and (value.dtype.kind not in kinds or value.dtype.itemsize > itemsize
                                  or value.shape != shape):
            raise LabelFormatError(f"{path}: pred/{name} is {value.dtype} {value.shape}, not {what} "
                                   f"(M = {count} voxels)")


def _all_forecast_classes(label: np.ndarray, gmo_classes: str = "one") -> bool:
    """True when every uint8 label is a forecast class because every id from the smallest label
    to the largest is one (two vectorised passes; False sends the caller to the exact count)."""
    return not len(label) or bool(_FORECAST_CLASS[gmo_classes][int(label.min()):int(label.max()) + 1].all())


def _check_labels(path, label: np.ndarray, gmo_classes: str, error: type[Exception]) -> None:
    """``error`` naming ``path`` unless every label is a forecast class of ``gmo_classes``."""
    label = np.asarray(label)
    if label.dtype != np.uint8:
        if label.dtype.kind not in "iub" or (len(label) and (label.min() < 0 or label.max() > 255)):
            raise error(f"{path}: labels must be uint8 class ids, got {label.dtype}")
        label = label.astype(np.uint8)
    bad = [] if _all_forecast_classes(label, gmo_classes) else \
        np.setdiff1d(np.flatnonzero(np.bincount(label, minlength=1)), FORECAST_CLASSES[gmo_classes])
    if len(bad):  # FREE is never listed, IGNORE (255) is the ground truth's alone (docs/format.md)
        named = ", ".join(f"{c} {n}" for c, n in _class_names(gmo_classes).items())
        raise error(f"{path}: labels {bad.tolist()} are not forecast classes ({named})")


def _class_names(gmo_classes: str) -> dict[int, str]:
    from cam4docc.tasks import LABEL_CLASSES

    return LABEL_CLASSES[gmo_classes]


def writer_gmo_classes(writer: dict[str, Any] | None) -> str:
    """How a writer's forecasts name GMO: ``eight`` when its ``writer.json`` says so
    (``forecast_fields(..., gmo_classes="eight")``), ``one`` otherwise (and without a writer)."""
    return "eight" if isinstance(writer, dict) and writer.get("gmo_classes") == "eight" else "one"


def read_prediction(pred_dir: str | os.PathLike, sequence_id: str) -> dict[str, np.ndarray]:
    """Dense forecast: ``occupancy`` uint8 (Nf+1) x X x Y x Z, and ``instances`` int32 of the
    same shape when stored. Flow stays sparse: ``flow`` = list per t of (flat index M, M x 3)."""
    sparse = read_sparse_prediction(pred_dir, sequence_id)
    result = {"occupancy": sparse.to_dense("label", np.uint8, FREE)}
    if "instance" in sparse.values:
        result["instances"] = sparse.to_dense("instance", np.int32, 0)
    if "flow" in sparse.values:
        result["flow"] = [
            (index, values["flow"]) for index, values in (sparse.frame(t) for t in range(sparse.num_frames))
        ]
    return result


# --------------------------------------------------------------------------- who wrote a folder
def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 (hex) of a file's bytes, streamed once in 1 MiB reads (a checkpoint's
    identity: the same path retrained is another writer)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(functools.partial(handle.read, 1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def forecast_fields(task: int, grid: VoxelGrid, gmo_classes: str = "one") -> dict[str, Any]:
    """What a writer's forecasts are, for its ``writer.json``: ``task`` (1-4), ``classes`` (the
    names of the class ids it forecasts, e.g. ["GMO", "GSO"]) and ``grid`` (lower, upper metres,
    voxel size); ``cam4docc eval`` refuses to score them as another task or on another grid.
    ``gmo_classes="eight"``: forecasts of the eight GMO categories (ids 1..8, GSO 9), recorded as
    ``gmo_classes: "eight"`` and the categories' names (a one-class record is as before)."""
    fields = {"task": int(task), "classes": list(get_task(task, gmo_classes).class_names), "grid": grid_fields(grid)}
    return fields | ({"gmo_classes": "eight"} if check_gmo_classes(gmo_classes) == "eight" else {})


def grid_fields(grid: VoxelGrid) -> dict[str, Any]:
    """A grid as ``writer.json`` records it (as ``index.json`` does)."""
    return {"lower": [float(v) for v in grid.lower], "upper": [float(v) for v in grid.upper],
            "voxel_size": float(grid.voxel_size)}


def writer_id(writer: dict[str, Any]) -> str:
    """A short stable id of a writer record (stored in every file it writes)."""
    return hashlib.sha256(json.dumps(writer, sort_keys=True).encode()).hexdigest()[:16]


def read_writer(pred_dir: str | os.PathLike) -> dict[str, Any] | None:
    """``PRED/writer.json`` (None when there is none)."""
    path = Path(pred_dir) / WRITER_FILE
    if not path.is_file():
        return None
    try:
        writer = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise LabelFormatError(f"{path}: broken JSON: {error}") from error
    if not isinstance(writer, dict):
        raise LabelFormatError(f"{path}: expected a JSON object")
    return writer


def describe_writer(writer: dict[str, Any]) -> str:
    """One line naming a writer: its fields but the ones ``forecast_fields`` derives from the
    task (classes, grid), a SHA-256 shortened to 12 digits."""
    return ", ".join(f"{key} {str(value)[:12] if key.endswith('sha256') else value}"
                     for key, value in writer.items() if value is not None and key not in ("classes", "grid"))


def claim_folder(pred_dir: str | os.PathLike, writer: dict[str, Any], overwrite: bool = False) -> Path:
    """Make ``pred_dir`` the folder of ``writer`` (e.g. {"method": "checkpoint", "checkpoint": ...,
    "checkpoint_sha256": ..., **forecast_fields(task, grid)}) before writing into it. Refused
    (UserError) when it holds forecasts of another writer, or forecasts without a writer record;
    ``overwrite`` deletes its forecasts first."""
    pred_dir = Path(pred_dir)
    existing = read_writer(pred_dir)
    files = sorted(pred_dir.glob("*.npz")) if pred_dir.is_dir() else []
    if overwrite:
        for path in files + [pred_dir / WRITER_FILE]:
            path.unlink(missing_ok=True)
    elif existing is not None and existing != writer:
        raise UserError(
            f"{pred_dir}: holds forecasts of {describe_writer(existing)}, not of {describe_writer(writer)}; "
            "use another --out, or --overwrite to replace them"
        )
    elif existing is None and files:
        raise UserError(f"{pred_dir}: holds {len(files)} forecasts of an unknown writer (no {WRITER_FILE}); "
                        "use another --out, or --overwrite to replace them")
    pred_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(pred_dir / WRITER_FILE, writer)
    return pred_dir


def check_one_writer(pred_dir: str | os.PathLike, sequence_ids: list[str] | None = None) -> None:
    """LabelFormatError when the forecasts of ``pred_dir`` (those of ``sequence_ids``, or all)
    come from more than one writer (a file without a writer id counts as one more writer)."""
    pred_dir = Path(pred_dir)
    paths = sorted(pred_dir.glob("*.npz")) if sequence_ids is None else [
        path for path in (prediction_path(pred_dir, s) for s in sequence_ids) if path.is_file()]
    writers: Counter = Counter()
    example = {}
    for path in paths:
        try:
            arrays = read_npz(path, lambda name: name == "writer", limit=_member_limit_of_writer)
            stamp = str(arrays["writer"]) if "writer" in arrays else "none"
        except damaged_file_errors() as error:
            raise LabelFormatError(f"{path}: cannot read prediction: {type(error).__name__}: {error}") from error
        writers[stamp] += 1
        example.setdefault(stamp, path.name)
    if len(writers) > 1:
        parts = ", ".join(f"{count} by writer {stamp} (e.g. {example[stamp]})" for stamp, count in writers.items())
        raise LabelFormatError(f"{pred_dir}: forecasts of different writers are mixed: {parts}; "
                               "write each method into its own folder")
