"""``OccupancyIoU``: IoU_c, IoU_f, IoU~_f (``wIoU_f``) and per-step IoU, streaming and mergeable.

The metric accumulates, per class and per step t = 0..Nf, the voxel counts
(intersection, predicted, ground truth) over every sequence it sees; they are torch int64
states summed across processes (torchmetrics ``dist_reduce_fx="sum"``), so the IoU of a
distributed run is exactly the IoU of one process over the whole dataset. Percentages are
formed only in ``compute`` (pooled over the dataset, as the reference implementation does).
IoU_f is the mean of the per-step IoUs (the paper's formula) or, with ``iou_f="pooled"``, the IoU
of the counts pooled over t = 1..Nf (the reference code's); docs/protocol.md.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torchmetrics import Metric

from cam4docc.io.sparse import SparseFrames
from cam4docc.metrics.counts import (
    IOU_F_MODES,
    MetricInputError,
    check_pair,
    dense_batch_to_sparse,
    future_mean,
    iou_from_counts,
    occupancy_counts,
    pooled_future_iou,
    to_percent,
    weighted_future_mean,
)
from cam4docc.tasks import CLASS_NAMES, get_task

MEAN = "mean"


class OccupancyIoU(Metric):
    """IoU metrics of one task (1-4) over ``num_future`` future steps.

    ``update(gt, pred)``: gt SparseFrames with payload ``label`` (uint8: GMO 1, GSO 2,
    IGNORE 255) and pred SparseFrames with payload ``label``, both over the same grid and
    the Nf + 1 frames t = 0..Nf. ``compute()`` returns percentages (see ``summarise``).
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(self, task: int, num_future: int, iou_f: str = "mean", **kwargs: Any):
        super().__init__(**kwargs)
        if iou_f not in IOU_F_MODES:
            raise ValueError(f"iou_f must be one of {IOU_F_MODES}, got {iou_f!r}")
        self.iou_f = iou_f
        if int(num_future) < 1:
            raise ValueError(f"num_future must be >= 1, got {num_future!r}")
        self.task = int(task)
        self.num_future = int(num_future)
        self.classes = get_task(task).classes
        shape = (len(self.classes), self.num_future + 1)
        for name in ("intersection", "predicted", "target"):
            self.add_state(name, default=torch.zeros(shape, dtype=torch.int64), dist_reduce_fx="sum")
        self.add_state("num_sequences", default=torch.zeros((), dtype=torch.int64), dist_reduce_fx="sum")

    def update(self, gt: SparseFrames, pred: SparseFrames) -> None:  # type: ignore[override]
        """Add one sequence (Nf + 1 frames)."""
        check_pair(gt, pred, self.num_future + 1)
        counts = torch.from_numpy(occupancy_counts(gt, pred, self.classes))
        self.intersection += counts[0].to(self.intersection.device)
        self.predicted += counts[1].to(self.predicted.device)
        self.target += counts[2].to(self.target.device)
        self.num_sequences += 1

    def update_dense(self, gt, pred) -> None:
        """Add dense labels, numpy or torch, ``(B x) T x X x Y x Z`` class ids (gt may hold 255)."""
        gt_list, pred_list = dense_batch_to_sparse(gt, "label"), dense_batch_to_sparse(pred, "label")
        if len(gt_list) != len(pred_list):
            raise MetricInputError(f"batch size mismatch: ground truth {len(gt_list)}, prediction {len(pred_list)}")
        for gt_sample, pred_sample in zip(gt_list, pred_list):
            self.update(gt_sample, pred_sample)

    def compute(self) -> dict[str, Any]:
        return summarise(
            self.classes,
            self.intersection.cpu().numpy(),
            self.predicted.cpu().numpy(),
            self.target.cpu().numpy(),
            iou_f=self.iou_f,
        ) | {"task": self.task, "sequences": int(self.num_sequences)}


def summarise(classes, intersection: np.ndarray, predicted: np.ndarray, target: np.ndarray,
              iou_f: str = "mean") -> dict[str, Any]:
    """Pooled counts ``C x (Nf + 1)`` -> the result dictionary (percent, None = undefined).

    Keys: ``IoU_c``, ``IoU_f``, ``wIoU_f`` ({class name or "mean": value}), ``IoU_f_mode``
    (``iou_f``: ``mean`` of the per-step IoUs or ``pooled`` over t = 1..Nf), ``IoU_per_step``
    ({name: [IoU_t for t = 1..Nf]}), ``counts`` ({class: {intersection, predicted, gt}: lists
    over t = 0..Nf}) and ``undefined`` (how many per-class, per-step IoUs are undefined).
    The mean over classes is the mean of the per-class values (undefined if one is).
    """
    names = [CLASS_NAMES[c] for c in classes]
    per_step = iou_from_counts(intersection, predicted, target)  # C x T, NaN = undefined
    per_step_all = np.concatenate([per_step, per_step.mean(axis=0, keepdims=True)])
    keys = names + [MEAN]
    current = per_step_all[:, 0]
    if iou_f == "pooled":
        pooled = pooled_future_iou(intersection, predicted, target)
        future = np.concatenate([pooled, [pooled.mean()]])
    elif iou_f == "mean":
        future = future_mean(per_step_all)
    else:
        raise ValueError(f"iou_f must be one of {IOU_F_MODES}, got {iou_f!r}")
    weighted = weighted_future_mean(per_step_all)
    return {
        "IoU_c": {k: to_percent(v) for k, v in zip(keys, current)},
        "IoU_f": {k: to_percent(v) for k, v in zip(keys, future)},
        "wIoU_f": {k: to_percent(v) for k, v in zip(keys, weighted)},
        "IoU_f_mode": iou_f,
        "IoU_per_step": {k: [to_percent(v) for v in row[1:]] for k, row in zip(keys, per_step_all)},
        "counts": {
            name: {
                "intersection": intersection[c].tolist(),
                "predicted": predicted[c].tolist(),
                "gt": target[c].tolist(),
            }
            for c, name in enumerate(names)
        },
        "undefined": int(np.isnan(per_step).sum()),
    }
