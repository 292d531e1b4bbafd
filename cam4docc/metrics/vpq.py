"""3D video panoptic quality (VPQ) of instance forecasts, FIERY / PowerBEV style.

Per frame t, ground-truth and predicted instances (voxel sets) are matched one-to-one among
the pairs with IoU > ``iou_threshold`` (0.2 in the paper), maximising the summed IoU
(``scipy.optimize.linear_sum_assignment``; for thresholds >= 0.5 the candidates are already
unique and this is FIERY's matching). Temporal consistency follows FIERY's rule: a matched
pair (g, p) whose ground-truth instance g was last matched, earlier in the same sequence, to
a different predicted id counts as one false negative and one false positive instead of a
true positive, and g's remembered id becomes p. ``consistency="both"`` also requires the
predicted id p to have last matched g. Unmatched ground-truth instances present at t are
false negatives, unmatched predicted instances present at t false positives. Voxels the
ground truth ignores (label 255) are removed from the predicted instances first.

Counts are pooled over the dataset per step; ``compute`` forms
VPQ_t = sum IoU(TP_t) / (|TP_t| + |FP_t|/2 + |FN_t|/2) and combines the steps by the named
``normalisation`` (docs/protocol.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torchmetrics import Metric

from cam4docc.io.labels import IGNORE
from cam4docc.io.sparse import SparseFrames
from cam4docc.metrics.counts import (
    MetricInputError,
    check_frame_index,
    check_pair,
    dense_batch_to_sparse,
    remove_voxels,
    to_percent,
    values_at,
)

#: How the per-step VPQ_t (t = 0..Nf) become one number.
NORMALISATIONS = {
    "mean": "1/(Nf+1) * sum_{t=0..Nf} VPQ_t (the average over the Nf + 1 steps the formula sums)",
    "paper": "1/Nf * sum_{t=0..Nf} VPQ_t (exactly as printed in the paper; can exceed 100)",
    "pooled": "sum_t sum IoU(TP_t) / sum_t (|TP_t| + |FP_t|/2 + |FN_t|/2) (FIERY's / PowerBEV's code)",
}
CONSISTENCY = ("gt", "both")


#: Instance ids below this are counted with ``np.bincount`` (a table of this size); larger
#: ids (allowed: any int32) go through ``np.unique``.
BINCOUNT_MAX_ID = 1 << 20


def rank_ids(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Instance ids (M,) -> (present ids K sorted, > 0; their voxel counts K; rank M into
    the K ids, -1 for id 0 = none)."""
    ids = np.asarray(ids, dtype=np.int64)
    if len(ids) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    if ids.max() < BINCOUNT_MAX_ID:
        sizes = np.bincount(ids)
        sizes[0] = 0
        present = np.flatnonzero(sizes)
        table = np.full(len(sizes), -1, np.int64)
        table[present] = np.arange(len(present))
        return present, sizes[present], table[ids]
    present, rank, sizes = np.unique(ids, return_inverse=True, return_counts=True)
    if present[0] == 0:
        return present[1:], sizes[1:], rank - 1
    return present, sizes, rank


def match_frame(
    gt_index: np.ndarray,
    gt_ids: np.ndarray,
    pred_index: np.ndarray,
    pred_ids: np.ndarray,
    iou_threshold: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """One-to-one matching of one frame's instances.

    gt_index / pred_index: sorted flat voxel indices (M,), (Q,); gt_ids / pred_ids: their
    instance ids (0 = none). Returns (matched gt ids K, matched predicted ids K, their IoUs K
    as fractions, number of gt instances present, number of predicted instances present).
    """
    gt_unique, gt_size, gt_rank = rank_ids(gt_ids)
    pred_unique, pred_size, pred_rank = rank_ids(pred_ids)
    empty = np.zeros(0, np.int64)
    if len(gt_unique) == 0 or len(pred_unique) == 0:
        return empty, empty, np.zeros(0), len(gt_unique), len(pred_unique)
    # rank + 1 of the gt instance under every predicted voxel (0: no gt instance there)
    # one-byte ranks take the blocked lookup of values_at, the fast path for large frames
    rank_type = np.uint8 if len(gt_unique) < 255 else np.int64
    gt_at_pred = values_at(gt_index, (gt_rank + 1).astype(rank_type), pred_index, 0).astype(np.int64)
    both = (gt_at_pred > 0) & (pred_rank >= 0)
    pair = (gt_at_pred[both] - 1) * len(pred_unique) + pred_rank[both]
    intersection = np.bincount(pair, minlength=len(gt_unique) * len(pred_unique)).reshape(len(gt_unique), -1)
    gt_row, pred_col = np.nonzero(intersection)
    overlap = intersection[gt_row, pred_col]
    iou = overlap / (gt_size[gt_row] + pred_size[pred_col] - overlap)
    candidate = iou > iou_threshold
    gt_row, pred_col, iou = gt_row[candidate], pred_col[candidate], iou[candidate]
    if len(np.unique(gt_row)) < len(gt_row) or len(np.unique(pred_col)) < len(pred_col):
        # Below IoU 0.5 one instance can exceed the threshold with several others: assign.
        rows, row_of = np.unique(gt_row, return_inverse=True)
        cols, col_of = np.unique(pred_col, return_inverse=True)
        weight = np.zeros((len(rows), len(cols)))
        weight[row_of, col_of] = iou
        chosen_rows, chosen_cols = linear_sum_assignment(weight, maximize=True)
        keep = weight[chosen_rows, chosen_cols] > 0
        gt_row, pred_col = rows[chosen_rows[keep]], cols[chosen_cols[keep]]
        iou = weight[chosen_rows[keep], chosen_cols[keep]]
    return gt_unique[gt_row], pred_unique[pred_col], iou, len(gt_unique), len(pred_unique)


def sequence_panoptic_counts(
    gt: SparseFrames,
    pred: SparseFrames,
    ignore: SparseFrames | None = None,
    iou_threshold: float = 0.2,
    consistency: str = "gt",
) -> np.ndarray:
    """Per-step panoptic counts of one sequence.

    gt / pred: SparseFrames with payload ``instance`` (ids, 0 = none), frames t = 0..Nf.
    ignore: optional SparseFrames of the ground truth's ignored voxels (removed from pred).
    Returns float64 ``4 x T``: [sum of TP IoUs (fractions), TP, FP, FN].
    """
    check_pair(gt, pred)
    if consistency not in CONSISTENCY:
        raise ValueError(f"consistency must be one of {CONSISTENCY}, got {consistency!r}")
    if ignore is not None and ignore.num_frames != gt.num_frames:
        raise MetricInputError(f"ignore mask has {ignore.num_frames} frames, ground truth {gt.num_frames}")
    for payload, what in ((gt, "ground truth"), (pred, "prediction")):
        if "instance" not in payload.values:
            raise MetricInputError(f"{what} has no 'instance' payload (instance ids)")
        if len(payload.values["instance"]) and np.min(payload.values["instance"]) < 0:
            raise MetricInputError(f"{what}: negative instance ids (0 means none)")
    num_voxels = int(np.prod(gt.shape))
    counts = np.zeros((4, gt.num_frames))
    last_pred_of_gt: dict[int, int] = {}
    last_gt_of_pred: dict[int, int] = {}
    for t in range(gt.num_frames):
        gt_index, gt_values = gt.frame(t)
        pred_index, pred_values = pred.frame(t)
        check_frame_index(pred_index, num_voxels, "prediction", t)
        pred_ids = pred_values["instance"]
        if ignore is not None:
            pred_index, pred_ids = remove_voxels(pred_index, pred_ids, ignore.frame(t)[0])
        matched_gt, matched_pred, iou, num_gt, num_pred = match_frame(
            gt_index, gt_values["instance"], pred_index, pred_ids, iou_threshold
        )
        for g, p, value in zip(matched_gt.tolist(), matched_pred.tolist(), iou.tolist()):
            inconsistent = last_pred_of_gt.get(g, p) != p
            if consistency == "both":
                inconsistent = inconsistent or last_gt_of_pred.get(p, g) != g
            if inconsistent:
                counts[2, t] += 1
                counts[3, t] += 1
            else:
                counts[0, t] += value
                counts[1, t] += 1
            last_pred_of_gt[g] = p
            last_gt_of_pred[p] = g
        counts[2, t] += num_pred - len(matched_gt)
        counts[3, t] += num_gt - len(matched_gt)
    return counts


def combine_steps(
    iou_sum: np.ndarray, tp: np.ndarray, fp: np.ndarray, fn: np.ndarray, normalisation: str
) -> tuple[float, np.ndarray]:
    """Pooled per-step counts (T,) -> (VPQ fraction, VPQ_t fractions (T,)); NaN = undefined
    (no instance in ground truth or prediction at that step)."""
    if normalisation not in NORMALISATIONS:
        raise ValueError(f"normalisation must be one of {tuple(NORMALISATIONS)}, got {normalisation!r}")
    denominator = tp + fp / 2 + fn / 2
    with np.errstate(invalid="ignore", divide="ignore"):
        per_step = np.where(denominator > 0, iou_sum / np.where(denominator > 0, denominator, 1), np.nan)
    num_future = len(tp) - 1
    if normalisation == "mean":
        total = per_step.mean()
    elif normalisation == "paper":
        total = per_step.sum() / num_future
    else:
        total = iou_sum.sum() / denominator.sum() if denominator.sum() > 0 else np.nan
    return float(total), per_step


class VPQ(Metric):
    """3D VPQ over t = 0..Nf (percent), pooled over the dataset and mergeable across processes.

    ``update(gt_instances, pred_instances, ignore=None)``: SparseFrames with payload
    ``instance`` over t = 0..Nf; ``ignore`` the ground truth's ignored voxels, if any.
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(
        self,
        num_future: int,
        iou_threshold: float = 0.2,
        normalisation: str = "mean",
        consistency: str = "gt",
        **kwargs: Any,
    ):
        super().__init__(**kwargs)
        if int(num_future) < 1:
            raise ValueError(f"num_future must be >= 1, got {num_future!r}")
        if normalisation not in NORMALISATIONS:
            raise ValueError(f"normalisation must be one of {tuple(NORMALISATIONS)}, got {normalisation!r}")
        if consistency not in CONSISTENCY:
            raise ValueError(f"consistency must be one of {CONSISTENCY}, got {consistency!r}")
        if not 0.0 <= float(iou_threshold) < 1.0:
            raise ValueError(f"iou_threshold must be in [0, 1), got {iou_threshold!r}")
        self.num_future = int(num_future)
        self.iou_threshold = float(iou_threshold)
        self.normalisation = normalisation
        self.consistency = consistency
        steps = self.num_future + 1
        self.add_state("iou_sum", default=torch.zeros(steps, dtype=torch.float64), dist_reduce_fx="sum")
        for name in ("true_positive", "false_positive", "false_negative"):
            self.add_state(name, default=torch.zeros(steps, dtype=torch.int64), dist_reduce_fx="sum")

    def update(  # type: ignore[override]
        self, gt_instances: SparseFrames, pred_instances: SparseFrames, ignore: SparseFrames | None = None
    ) -> None:
        check_pair(gt_instances, pred_instances, self.num_future + 1)
        counts = sequence_panoptic_counts(gt_instances, pred_instances, ignore, self.iou_threshold, self.consistency)
        self.iou_sum += torch.from_numpy(counts[0]).to(self.iou_sum.device)
        self.true_positive += torch.from_numpy(counts[1].astype(np.int64)).to(self.true_positive.device)
        self.false_positive += torch.from_numpy(counts[2].astype(np.int64)).to(self.false_positive.device)
        self.false_negative += torch.from_numpy(counts[3].astype(np.int64)).to(self.false_negative.device)

    def update_dense(self, gt_instances, pred_instances, gt_labels=None) -> None:
        """Add dense instance ids, numpy or torch, ``(B x) T x X x Y x Z`` (0 = none); the
        voxels where ``gt_labels`` (same shape) is 255 are ignored."""
        gt_list = dense_batch_to_sparse(gt_instances, "instance")
        pred_list = dense_batch_to_sparse(pred_instances, "instance")
        if gt_labels is None:
            ignore_list = [None] * len(gt_list)
        else:
            if hasattr(gt_labels, "detach"):
                gt_labels = gt_labels.detach().cpu().numpy()
            ignore_list = dense_batch_to_sparse(np.asarray(gt_labels) == IGNORE, "ignored")
        if not len(gt_list) == len(pred_list) == len(ignore_list):
            raise MetricInputError(f"batch size mismatch: ground truth {len(gt_list)}, prediction {len(pred_list)}")
        for gt_sample, pred_sample, ignore in zip(gt_list, pred_list, ignore_list):
            self.update(gt_sample, pred_sample, ignore)

    def compute(self) -> dict[str, Any]:
        """``VPQ`` (percent or None), ``VPQ_per_step`` (t = 0..Nf), the pooled counts and options."""
        counts = np.stack(
            [
                self.iou_sum.cpu().numpy(),
                *(s.cpu().numpy() for s in (self.true_positive, self.false_positive, self.false_negative)),
            ]
        )
        return summarise_vpq(counts, self.iou_threshold, self.normalisation, self.consistency)


def summarise_vpq(counts: np.ndarray, iou_threshold: float, normalisation: str, consistency: str) -> dict[str, Any]:
    """Pooled counts ``4 x (Nf + 1)`` ([sum of TP IoUs, TP, FP, FN]) -> ``VPQ`` (percent, None
    = undefined), ``VPQ_per_step`` (t = 0..Nf), ``VPQ_counts`` and ``VPQ_options``."""
    iou_sum, tp, fp, fn = np.asarray(counts[0], np.float64), *(np.asarray(c).astype(np.int64) for c in counts[1:])
    total, per_step = combine_steps(iou_sum, tp, fp, fn, normalisation)
    return {
        "VPQ": to_percent(total),
        "VPQ_per_step": [to_percent(v) for v in per_step],
        "VPQ_counts": {"iou_sum": iou_sum.tolist(), "TP": tp.tolist(), "FP": fp.tolist(), "FN": fn.tolist()},
        "VPQ_options": {"iou_threshold": iou_threshold, "normalisation": normalisation, "consistency": consistency},
    }
