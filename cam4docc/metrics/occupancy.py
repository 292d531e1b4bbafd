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
from cam4docc.tasks import CLASS_NAMES, EIGHT_GSO, GMO, GSO, LABEL_CLASSES, check_gmo_classes, get_task

MEAN = "mean"
#: The key of the union of the eight GMO categories (the one-class GMO) in an eight-class result.
UNION = "GMO"
#: Eight-class label id -> one-class label id (categories 1..8 -> GMO, 9 -> GSO; FREE, IGNORE kept).
ONE_CLASS_OF_EIGHT = np.arange(256, dtype=np.uint8)
ONE_CLASS_OF_EIGHT[1:EIGHT_GSO] = GMO
ONE_CLASS_OF_EIGHT[EIGHT_GSO] = GSO


def one_class_view(frames):
    """Eight-class labels or forecast (SparseFrames / UnorderedFrames, payload ``label``) as
    one-class ones: the same voxels, categories 1..8 -> GMO 1 and GSO 9 -> 2 (the union; V1.1)."""
    import dataclasses

    values = dict(frames.values)
    values["label"] = ONE_CLASS_OF_EIGHT[np.asarray(values["label"], np.uint8)]
    return dataclasses.replace(frames, values=values)


def class_names(classes, gmo_classes: str = "one") -> list[str]:
    """The names of the class ids ``classes`` in labels of ``gmo_classes`` (``tasks.LABEL_CLASSES``)."""
    return [LABEL_CLASSES[check_gmo_classes(gmo_classes)][c] for c in classes]


class OccupancyIoU(Metric):
    """IoU metrics of one task (1-4) over ``num_future`` future steps.

    ``update(gt, pred)``: gt SparseFrames with payload ``label`` (uint8: GMO 1, GSO 2,
    IGNORE 255) and pred SparseFrames with payload ``label``, both over the same grid and
    the Nf + 1 frames t = 0..Nf. ``compute()`` returns percentages (see ``summarise``).
    ``gmo_classes="eight"``: labels and forecasts of the eight GMO categories (1..8, GSO 9;
    ``tasks.get_task``): scored per category, and their union as the one-class ``GMO`` too.
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(self, task: int, num_future: int, iou_f: str = "mean", gmo_classes: str = "one", **kwargs: Any):
        super().__init__(**kwargs)
        if iou_f not in IOU_F_MODES:
            raise ValueError(f"iou_f must be one of {IOU_F_MODES}, got {iou_f!r}")
        self.iou_f = iou_f
        if int(num_future) < 1:
            raise ValueError(f"num_future must be >= 1, got {num_future!r}")
        self.task = int(task)
        self.num_future = int(num_future)
        self.gmo_classes = check_gmo_classes(gmo_classes)
        self.classes = get_task(task, gmo_classes).classes
        shape = (len(self.classes), self.num_future + 1)
        for name in ("intersection", "predicted", "target"):
            self.add_state(name, default=torch.zeros(shape, dtype=torch.int64), dist_reduce_fx="sum")
        if self.gmo_classes == "eight":  # the union of the eight categories, counted apart (one-class)
            self.union_classes = get_task(task).classes
            union_shape = (len(self.union_classes), self.num_future + 1)
            for name in ("union_intersection", "union_predicted", "union_target"):
                self.add_state(name, default=torch.zeros(union_shape, dtype=torch.int64), dist_reduce_fx="sum")
        self.add_state("num_sequences", default=torch.zeros((), dtype=torch.int64), dist_reduce_fx="sum")

    def update(self, gt: SparseFrames, pred: SparseFrames) -> None:  # type: ignore[override]
        """Add one sequence (Nf + 1 frames)."""
        check_pair(gt, pred, self.num_future + 1)
        counts = torch.from_numpy(occupancy_counts(gt, pred, self.classes))
        self.intersection += counts[0].to(self.intersection.device)
        self.predicted += counts[1].to(self.predicted.device)
        self.target += counts[2].to(self.target.device)
        if self.gmo_classes == "eight":
            union = torch.from_numpy(occupancy_counts(one_class_view(gt), one_class_view(pred), self.union_classes))
            self.union_intersection += union[0].to(self.union_intersection.device)
            self.union_predicted += union[1].to(self.union_predicted.device)
            self.union_target += union[2].to(self.union_target.device)
        self.num_sequences += 1

    def update_dense(self, gt, pred) -> None:
        """Add dense labels, numpy or torch, ``(B x) T x X x Y x Z`` class ids (gt may hold 255)."""
        gt_list, pred_list = dense_batch_to_sparse(gt, "label"), dense_batch_to_sparse(pred, "label")
        if len(gt_list) != len(pred_list):
            raise MetricInputError(f"batch size mismatch: ground truth {len(gt_list)}, prediction {len(pred_list)}")
        for gt_sample, pred_sample in zip(gt_list, pred_list):
            self.update(gt_sample, pred_sample)

    def compute(self) -> dict[str, Any]:
        counts = [getattr(self, name).cpu().numpy() for name in ("intersection", "predicted", "target")]
        if self.gmo_classes == "eight":
            union = [getattr(self, f"union_{name}").cpu().numpy() for name in ("intersection", "predicted", "target")]
            result = summarise_eight(self.classes, np.stack(counts), np.stack(union), iou_f=self.iou_f)
        else:
            result = summarise(self.classes, *counts, iou_f=self.iou_f)
        return result | {"task": self.task, "sequences": int(self.num_sequences)}


def summarise(classes, intersection: np.ndarray, predicted: np.ndarray, target: np.ndarray,
              iou_f: str = "mean", gmo_classes: str = "one") -> dict[str, Any]:
    """Pooled counts ``C x (Nf + 1)`` -> the result dictionary (percent, None = undefined).

    Keys: ``IoU_c``, ``IoU_f``, ``wIoU_f`` ({class name or "mean": value}), ``IoU_f_mode``
    (``iou_f``: ``mean`` of the per-step IoUs or ``pooled`` over t = 1..Nf), ``IoU_per_step``
    ({name: [IoU_t for t = 1..Nf]}), ``counts`` ({class: {intersection, predicted, gt}: lists
    over t = 0..Nf}) and ``undefined`` (how many per-class, per-step IoUs are undefined).
    The mean over classes is the mean of the per-class values (undefined if one is).
    ``gmo_classes="eight"`` (``classes`` of ``tasks.get_task(task, "eight")``): classes are named
    by category, and the mean is over the eight GMO categories whose IoU is defined (GSO not in
    it; undefined when none is): a category absent from a split is routine, not a failure.
    """
    names = [CLASS_NAMES[c] for c in classes] if gmo_classes == "one" else class_names(classes, gmo_classes)
    per_step = iou_from_counts(intersection, predicted, target)  # C x T, NaN = undefined
    keys = names + [MEAN]
    if iou_f not in IOU_F_MODES:
        raise ValueError(f"iou_f must be one of {IOU_F_MODES}, got {iou_f!r}")
    pooled = pooled_future_iou(intersection, predicted, target) if iou_f == "pooled" else None
    if gmo_classes == "one":
        per_step_all = np.concatenate([per_step, per_step.mean(axis=0, keepdims=True)])
        future = np.concatenate([pooled, [pooled.mean()]]) if pooled is not None else future_mean(per_step_all)
        weighted = weighted_future_mean(per_step_all)
    else:  # the mean of the defined categories' values
        categories = [i for i, c in enumerate(classes) if c < EIGHT_GSO]
        per_class_future = pooled if pooled is not None else future_mean(per_step)
        per_class_weighted = weighted_future_mean(per_step)
        per_step_all = np.concatenate([per_step, _defined_mean(per_step[categories])[None]])
        future = np.concatenate([per_class_future, [_defined_mean(per_class_future[categories])]])
        weighted = np.concatenate([per_class_weighted, [_defined_mean(per_class_weighted[categories])]])
    current = per_step_all[:, 0]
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


def _defined_mean(values: np.ndarray) -> np.ndarray:
    """The mean over the first axis of the finite values, NaN where none is."""
    values = np.asarray(values, np.float64)
    finite = np.isfinite(values)
    count = finite.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, np.where(finite, values, 0.0).sum(axis=0) / np.maximum(count, 1), np.nan)


#: The per-class entries of a result that the union (one-class GMO) joins in an eight-class one.
PER_CLASS_KEYS = ("IoU_c", "IoU_f", "wIoU_f", "IoU_per_step")


def summarise_eight(classes, counts: np.ndarray, union_counts: np.ndarray, iou_f: str = "mean") -> dict[str, Any]:
    """The result of eight-class counts ``3 x C x (Nf + 1)`` (``classes``: the eight categories,
    then GSO for tasks 3, 4) and of the same forecasts' one-class counts ``3 x C' x (Nf + 1)``
    (categories joined: ``one_class_view``): ``summarise(..., gmo_classes="eight")`` (each
    category by name, GSO, ``mean`` over the defined categories), the union's ``GMO`` entry
    added to each per-class table and to ``counts``, and the whole one-class result under
    ``one_class`` (GMO, GSO and their mean: the V1.1 figures); ``gmo_classes``: "eight",
    ``classes``: the scored names."""
    result = summarise(classes, *counts, iou_f=iou_f, gmo_classes="eight")
    union_classes = (GMO, GSO) if EIGHT_GSO in classes else (GMO,)
    one_class = summarise(union_classes, *union_counts, iou_f=iou_f)
    for key in PER_CLASS_KEYS:
        result[key][UNION] = one_class[key][UNION]
    result["counts"][UNION] = one_class["counts"][UNION]
    result["one_class"] = {key: one_class[key] for key in (*PER_CLASS_KEYS, "undefined")}
    result["gmo_classes"] = "eight"
    result["classes"] = class_names(classes, "eight")
    return result
