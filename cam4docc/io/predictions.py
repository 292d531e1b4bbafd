"""Forecasts of users' models (and ours), in the format ``cam4docc eval`` reads.

Layout (``docs/format.md``)::

    PRED/<sequence_id>.npz   occupancy (+ instances, + flow) of t = 0..Nf, sparse, compressed

Only voxels whose class is not FREE are stored, with payloads ``label`` (uint8 task class
ids), ``instance`` (int32, when given) and ``flow`` (float32 x 3 metres, when given).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cam4docc.io.atomic import atomic_path
from cam4docc.io.labels import FREE, IGNORE, LabelFormatError
from cam4docc.io.sparse import SparseFrames


def write_prediction(
    pred_dir: str | os.PathLike,
    sequence_id: str,
    occupancy: np.ndarray,
    instances: np.ndarray | None = None,
    flow: np.ndarray | None = None,
) -> Path:
    """Store one sequence's forecast.

    occupancy: uint8 (Nf + 1) x X x Y x Z of the task's class ids (0 free/other, 1 GMO, 2 GSO).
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
            values["instance"] = _check(instances, occupancy.shape, "instances", sequence_id)[t].reshape(-1)[index].astype(np.int32)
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
    values = {"label": label.astype(np.uint8)}
    if "instance" in prediction.values:
        values["instance"] = prediction.values["instance"].astype(np.int32)
    if "flow" in prediction.values:
        values["flow"] = prediction.values["flow"].astype(np.float32).reshape(-1, 3)
    sparse = SparseFrames(prediction.shape, prediction.offsets, prediction.index, values)
    path = Path(pred_dir) / f"{sequence_id}.npz"
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, shape=np.asarray(prediction.shape, np.int64), **sparse.encode("pred"))
    return path


def _check(array: np.ndarray, shape: tuple, name: str, sequence_id: str) -> np.ndarray:
    array = np.asarray(array)
    if array.shape != tuple(shape):
        raise ValueError(f"{sequence_id}: {name} must have shape {tuple(shape)}, got {array.shape}")
    return array


def prediction_path(pred_dir: str | os.PathLike, sequence_id: str) -> Path:
    return Path(pred_dir) / f"{sequence_id}.npz"


def read_sparse_prediction(pred_dir: str | os.PathLike, sequence_id: str) -> SparseFrames:
    """A stored forecast as SparseFrames (payloads ``label``, maybe ``instance``, ``flow``)."""
    path = prediction_path(pred_dir, sequence_id)
    if not path.is_file():
        raise LabelFormatError(f"sequence {sequence_id!r}: no prediction file {path}")
    try:
        with np.load(path) as npz:
            arrays = {key: npz[key] for key in npz.files}
        return SparseFrames.decode(arrays, "pred", tuple(arrays["shape"].tolist()))
    except (OSError, ValueError, KeyError) as error:
        raise LabelFormatError(f"{path}: cannot read prediction: {error}") from None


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
