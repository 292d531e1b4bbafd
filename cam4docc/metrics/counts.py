"""Pure functions behind the metrics: sparse confusion counts and the paper's formulas.

Everything here works on ``SparseFrames`` (flat voxel indices sorted inside each frame),
never on dense 10 M-voxel label arrays: the counts merge the sorted frames block by block
(``metrics.kernels.count_frames``). A ground truth whose voxels come in no order
(``UnorderedFrames``, a fine task's labels as eval reads them) is counted through the
prediction's codes packed 2 bits a voxel into arrays kept per thread
(``count_unordered_frames``), so it needs no sort. The
formulas are written out in ``docs/protocol.md``.
"""

from __future__ import annotations

import threading
from typing import Sequence

import numpy as np

from cam4docc.io.labels import IGNORE
from cam4docc.io.sparse import SparseFrames, UnorderedFrames


class MetricInputError(ValueError):
    """Ground truth and prediction do not fit together (shape, frame count, bad indices)."""


# --------------------------------------------------------------------------- inputs
def dense_batch_to_sparse(array, name: str) -> list[SparseFrames]:
    """Dense ids, numpy or torch, ``T x X x Y x Z`` or ``B x T x X x Y x Z`` (e.g. a model's
    argmax in validation) -> one SparseFrames per sample with payload ``name`` (0 not stored)."""
    if hasattr(array, "detach"):
        array = array.detach().cpu().numpy()
    array = np.asarray(array)
    if array.ndim == 4:
        array = array[None]
    if array.ndim != 5:
        raise MetricInputError(f"dense {name} must be T x X x Y x Z or B x T x X x Y x Z, got shape {array.shape}")
    return [SparseFrames.from_dense(sample, name, 0) for sample in array]


# --------------------------------------------------------------------------- validation
def check_pair(gt: SparseFrames, pred: SparseFrames, num_frames: int | None = None) -> None:
    """Raise MetricInputError unless ``gt`` and ``pred`` cover the same grid and frames."""
    if tuple(gt.shape) != tuple(pred.shape):
        raise MetricInputError(f"grid shape mismatch: ground truth {tuple(gt.shape)}, prediction {tuple(pred.shape)}")
    if gt.num_frames != pred.num_frames:
        raise MetricInputError(
            f"frame count mismatch: ground truth has {gt.num_frames} frames (t = 0..Nf), prediction {pred.num_frames}"
        )
    if num_frames is not None and gt.num_frames != num_frames:
        raise MetricInputError(f"expected {num_frames} frames (t = 0..Nf), got {gt.num_frames}")


def check_frame_index(index: np.ndarray, num_voxels: int, what: str, t: int) -> None:
    """Flat indices of one frame must be strictly increasing and inside the grid: duplicates
    would count a voxel twice."""
    if len(index) == 0:
        return
    if index[0] < 0 or index[-1] >= num_voxels:
        raise MetricInputError(f"{what} frame {t}: voxel index outside the grid of {num_voxels} voxels")
    if len(index) > 1 and not np.all(index[1:] > index[:-1]):
        raise MetricInputError(f"{what} frame {t}: voxel indices must be strictly increasing (duplicate voxels?)")


#: Voxels per block of the blocked lookup: its 256 KiB scratch array stays in the L2 cache.
SCRATCH_BLOCK = 1 << 18
#: Queries from which the blocked lookup beats binary search.
SCRATCH_MIN_QUERY = 4096
_SCRATCH = threading.local()


def _values_at_blocked(sorted_index: np.ndarray, values: np.ndarray, query: np.ndarray) -> np.ndarray:
    """``values_at`` for one-byte values, fill 0 and sorted ``query``: block by block of the
    flat range, scatter the frame's values into a small zeroed scratch array, gather at the
    queries, zero it again. O(M + Q) with no binary search and no grid-sized array."""
    scratch = getattr(_SCRATCH, "array", None)
    if scratch is None:
        scratch = _SCRATCH.array = np.zeros(SCRATCH_BLOCK, np.uint8)
    scratch = scratch.view(values.dtype)
    out = np.zeros(len(query), values.dtype)
    end = max(int(sorted_index[-1]), int(query[-1])) + 1
    bounds = np.arange(0, end + SCRATCH_BLOCK, SCRATCH_BLOCK)
    index_at = np.searchsorted(sorted_index, bounds)
    query_at = np.searchsorted(query, bounds)
    for block in range(len(bounds) - 1):
        i0, i1, q0, q1 = index_at[block], index_at[block + 1], query_at[block], query_at[block + 1]
        if q0 == q1 or i0 == i1:
            continue
        local = sorted_index[i0:i1] - bounds[block]
        try:
            scratch[local] = values[i0:i1]
            out[q0:q1] = scratch[query[q0:q1] - bounds[block]]
        finally:
            scratch[local] = 0
    return out


def values_at(sorted_index: np.ndarray, values: np.ndarray, query: np.ndarray, fill) -> np.ndarray:
    """``values`` of the sparse frame (``sorted_index`` M, ``values`` M) at the sorted flat
    indices ``query`` (Q,), ``fill`` where the frame has no voxel. Returns (Q,) of ``values.dtype``.

    One-byte values with ``fill == 0`` and many queries use the blocked scatter/gather
    (O(M + Q)); anything else binary search (O(Q log M))."""
    values = np.asarray(values)
    if len(sorted_index) == 0 or len(query) == 0:
        return np.full(len(query), fill, dtype=values.dtype)
    if values.dtype.itemsize == 1 and fill == 0 and len(query) >= SCRATCH_MIN_QUERY:
        return _values_at_blocked(sorted_index, values, query)
    out = np.full(len(query), fill, dtype=values.dtype)
    position = np.searchsorted(sorted_index, query)
    position[position == len(sorted_index)] = 0
    hit = sorted_index[position] == query
    out[hit] = values[position[hit]]
    return out


def remove_voxels(index: np.ndarray, values: np.ndarray, removed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop the voxels of a sparse frame (``index`` M sorted, ``values`` M) that are in
    ``removed`` (sorted flat indices)."""
    if len(removed) == 0 or len(index) == 0:
        return index, values
    keep = ~values_at(removed, np.ones(len(removed), bool), index, False)
    return index[keep], values[keep]


# --------------------------------------------------------------------------- occupancy counts
def _as_labels(labels: np.ndarray, what: str, t: int) -> np.ndarray:
    """Class ids as uint8 (ids are 0..255 by the format); anything else is an input error."""
    labels = np.asarray(labels)
    if labels.dtype == np.uint8:
        return labels
    if labels.dtype.kind not in "iub" or (len(labels) and (labels.min() < 0 or labels.max() > 255)):
        raise MetricInputError(f"{what} frame {t}: class ids must be integers in 0..255, got dtype {labels.dtype}")
    return labels.astype(np.uint8)


def occupancy_counts(gt: SparseFrames | UnorderedFrames, pred: SparseFrames, classes: Sequence[int]) -> np.ndarray:
    """Confusion counts of one sequence.

    gt: SparseFrames, payload ``label`` (uint8 class ids; IGNORE = 255; unlisted voxels FREE),
    or UnorderedFrames of the same (``io.labels.read_fine_task_labels``: no sort needed).
    pred: SparseFrames, payload ``label`` (unlisted voxels FREE).
    classes: the C class ids to score.
    Returns int64 ``3 x C x T``: [intersection, predicted, ground truth] voxel counts per class
    and frame, with the ground truth's IGNORE voxels removed from the prediction as well.
    """
    return _counts(gt, pred, classes, None)[0]


def occupancy_and_held_counts(gt: SparseFrames | UnorderedFrames, pred: SparseFrames,
                              classes: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """``occupancy_counts(gt, pred, classes)`` and, in the same pass, those of ``pred``'s t = 0
    frame held still for every frame (``metrics.motion.held_counts``): two int64 ``3 x C x T``."""
    return _counts(gt, pred, classes, 0)


def _counts(gt: SparseFrames | UnorderedFrames, pred: SparseFrames, classes: Sequence[int],
            held_frame: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The compiled count of every frame (``metrics.kernels.count_frames``, or
    ``count_unordered_frames`` for UnorderedFrames): the counts, and those of the prediction's
    frame ``held_frame`` against every frame (zeros when None)."""
    from cam4docc.metrics import kernels  # (numba, imported when first needed)

    check_pair(gt, pred)
    classes = np.asarray([int(c) for c in classes], np.int64)
    shape = (3, len(classes), gt.num_frames)
    counts, held = np.zeros(shape, np.int64), np.zeros(shape, np.int64)
    if len(classes) and (classes.min() < 0 or classes.max() > 255):
        raise MetricInputError(f"class ids must be in 0..255, got {classes.tolist()}")
    if isinstance(gt, UnorderedFrames) and (len(classes) > kernels.MAX_PACKED_CODES - 2 or held_frame not in (0, None)):
        gt = gt.sorted()
    gt_label = _labels_of(gt, "ground truth")
    pred_label = _labels_of(pred, "prediction")
    num_voxels = int(np.prod(gt.shape))
    gt_offsets, pred_offsets = np.array(gt.offsets, np.int64), np.array(pred.offsets, np.int64)  # (writable)
    if isinstance(gt, UnorderedFrames):
        status = kernels.count_unordered_frames(
            gt_offsets, gt.index, gt_label, pred_offsets,
            pred.index if pred.index.dtype == np.int32 else np.asarray(pred.index, np.int64), pred_label,
            held_frame == 0, classes, IGNORE, num_voxels,
            *_packed_scratch(num_voxels, kernels.packed_bits(len(classes))), counts, held,
        )  # fmt: skip
    else:
        status = kernels.count_frames(
            gt_offsets, np.asarray(gt.index, np.int64), gt_label, pred_offsets, np.asarray(pred.index, np.int64),
            pred_label,
            -1 if held_frame is None or pred.num_frames == 0 else held_frame, classes, IGNORE,
            num_voxels, counts, held,
        )  # fmt: skip
    if status == kernels.GT_OUTSIDE:
        raise MetricInputError(f"ground truth: voxel index outside the grid of {num_voxels} voxels")
    if status:
        t, kind = divmod(status, 4)
        if kind == kernels.OUTSIDE:
            raise MetricInputError(f"prediction frame {t}: voxel index outside the grid of {np.prod(gt.shape)} voxels")
        raise MetricInputError(f"prediction frame {t}: voxel indices must be strictly increasing (duplicate voxels?)")
    return counts, held


def _packed_scratch(num_voxels: int, bits: int) -> tuple[np.ndarray, np.ndarray]:
    """This thread's two zeroed uint8 arrays of ``bits`` bits per voxel (2.6 MB each on
    Cam4DOcc's grid at 2 bits), kept between calls; ``count_unordered_frames`` leaves them zeroed."""
    size = -(-num_voxels * bits // 8)
    scratch = getattr(_SCRATCH, "packed", None)
    if scratch is None or len(scratch[0]) != size:
        scratch = _SCRATCH.packed = (np.zeros(size, np.uint8), np.zeros(size, np.uint8))
    return scratch


def _labels_of(frames: SparseFrames | UnorderedFrames, what: str) -> np.ndarray:
    """Payload ``label`` as uint8 (``_as_labels`` of each frame when it is not uint8 already)."""
    labels = np.asarray(frames.values["label"])
    if labels.dtype == np.uint8:
        return labels
    return np.concatenate([_as_labels(labels[lo:hi], what, t) for t, (lo, hi) in
                           enumerate(zip(frames.offsets[:-1], frames.offsets[1:]))] or [np.zeros(0, np.uint8)])


def occupancy_counts_dense(gt: np.ndarray, pred: np.ndarray, classes: Sequence[int]) -> np.ndarray:
    """Slow, obviously correct reference of ``occupancy_counts`` on dense ``T x X x Y x Z``
    label arrays. Returns int64 ``3 x C x T``."""
    counts = np.zeros((3, len(classes), gt.shape[0]), dtype=np.int64)
    scored = gt != IGNORE
    for c, cls in enumerate(classes):
        for t in range(gt.shape[0]):
            counts[0, c, t] = np.sum((pred[t] == cls) & (gt[t] == cls))
            counts[1, c, t] = np.sum((pred[t] == cls) & scored[t])
            counts[2, c, t] = np.sum(gt[t] == cls)
    return counts


# --------------------------------------------------------------------------- formulas
def iou_from_counts(intersection: np.ndarray, predicted: np.ndarray, target: np.ndarray) -> np.ndarray:
    """IoU = I / (P + G - I) elementwise (fraction, float64); NaN where the union is 0
    (the class is absent in both ground truth and prediction: undefined, not 0)."""
    intersection = np.asarray(intersection, dtype=np.float64)
    union = np.asarray(predicted, dtype=np.float64) + np.asarray(target, dtype=np.float64) - intersection
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, intersection / np.where(union > 0, union, 1.0), np.nan)


#: How IoU_f combines the future steps t = 1..Nf (docs/protocol.md).
IOU_F_MODES = ("mean", "pooled")


def pooled_future_iou(intersection: np.ndarray, predicted: np.ndarray, target: np.ndarray) -> np.ndarray:
    """IoU_f with one confusion matrix over every future step: counts ``C x (Nf + 1)`` summed over
    t = 1..Nf, then I / (P + G - I) (the reference code's IoU_f). Returns C fractions, NaN = undefined."""
    return iou_from_counts(*(np.asarray(c)[..., 1:].sum(axis=-1) for c in (intersection, predicted, target)))


def future_mean(per_step: np.ndarray) -> np.ndarray:
    """IoU_f = (1/Nf) sum_{t=1..Nf} IoU_t over the last axis (t = 0..Nf); NaN if any term is."""
    per_step = np.asarray(per_step, dtype=np.float64)
    return per_step[..., 1:].mean(axis=-1)


def weighted_future_mean(per_step: np.ndarray) -> np.ndarray:
    """The paper's IoU~_f = (1/Nf) sum_{t=1..Nf} (1/t) sum_{k=1..t} IoU_k over the last axis
    (t = 0..Nf); NaN if any term is."""
    future = np.asarray(per_step, dtype=np.float64)[..., 1:]
    steps = np.arange(1, future.shape[-1] + 1)
    running_mean = np.cumsum(future, axis=-1) / steps
    return running_mean.mean(axis=-1)


def to_percent(value) -> float | None:
    """Fraction -> percent as a plain float, None (JSON null) when undefined."""
    value = float(value)
    return None if not np.isfinite(value) else 100.0 * value
