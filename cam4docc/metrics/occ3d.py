"""``Occ3DForecastIoU``: OccWorld's semantic forecasting metric on Occ3D-nuScenes, streaming and
mergeable across processes.

Per future step t, one 18 x 18 confusion matrix of voxel counts (rows: ground truth, columns:
forecast) summed over every window the metric sees: an int64 torch state summed across processes
(torchmetrics ``dist_reduce_fx="sum"``), so a distributed run gives exactly the figures of one
process over the whole set. From it, as OccWorld's ``multi_step_MeanIou`` (``utils/metric_util.py``,
called by ``eval_metric_stp3.py``) forms them from its pooled seen / correct / predicted counts:

- per class c in 0..16: seen = row c, predicted = column c, correct = the diagonal;
  IoU_c = correct / (seen + predicted - correct); mIoU_t = mean over the 17 classes;
- IoU_t: the binary IoU of occupied (label != 17) against free, the same way;
- reported at 1 / 2 / 3 s (future indices 1, 3, 5) and their mean (OccWorld's "avg val miou").

Named variants (``CLASS_MEANS``, ``MASKS``), each written in the result:
- ``class_mean="occworld"``: a class never seen in the ground truth counts as IoU 1 (OccWorld);
  ``"nanmean"``: a class whose IoU is 0 / 0 (neither seen nor forecast) is left out of the mean
  (``np.nanmean`` over Occ3D's ``diag / (rows + columns - diag)``, the NaN-mean of Occ3D's and
  I2-World's evaluations);
- ``mask="none"``: every voxel (OccWorld); ``"camera"``: only the ground truth's ``mask_camera``
  voxels (Occ3D's own evaluation); ``"lidar"``: only ``mask_lidar``.
Counting is exact (int64), where OccWorld accumulates in float32 (``torch.zeros(...).cuda()``):
above 2**24 voxels of a class its sums round, a few units in 10**7 of a count.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torchmetrics import Metric

from cam4docc import occ3d

CLASS_MEANS = {
    "occworld": "a class never seen in the ground truth counts as IoU 1 (OccWorld's multi_step_MeanIou)",
    "nanmean": "a class neither seen nor forecast (IoU 0/0) is left out of the mean (np.nanmean: Occ3D, I2-World)",
}
MASKS = {
    "none": "every voxel of the grid (OccWorld)",
    "camera": "only the ground truth's mask_camera voxels (Occ3D's evaluation)",
    "lidar": "only the ground truth's mask_lidar voxels",
}


class Occ3DForecastIoU(Metric):
    """mIoU (classes 0..16) and binary IoU per future step, pooled over windows.

    ``update(gt, pred, mask=None)``: ``gt`` and ``pred`` ``(B x) Nf x X x Y x Z`` integer labels
    0..17 (numpy or torch), each step in its own frame; ``mask`` the same shape, bool: the voxels
    to score (the ground truth's ``mask_camera`` for ``mask="camera"``), required unless
    ``mask="none"``. ``compute()`` returns percentages (``summarise``).
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(self, num_future: int = occ3d.NUM_FUTURE, class_mean: str = "occworld", mask: str = "none",
                 reported_steps: dict[int, float] | None = None, **kwargs: Any):
        super().__init__(**kwargs)
        if class_mean not in CLASS_MEANS:
            raise ValueError(f"class_mean must be one of {tuple(CLASS_MEANS)}, got {class_mean!r}")
        if mask not in MASKS:
            raise ValueError(f"mask must be one of {tuple(MASKS)}, got {mask!r}")
        if int(num_future) < 1:
            raise ValueError(f"num_future must be >= 1, got {num_future!r}")
        self.num_future, self.class_mean, self.mask = int(num_future), class_mean, mask
        steps = occ3d.REPORTED_STEPS if reported_steps is None else reported_steps
        self.reported_steps = {int(t): float(s) for t, s in steps.items() if int(t) < self.num_future}
        labels = occ3d.NUM_LABELS
        self.add_state("confusion", default=torch.zeros((self.num_future, labels, labels), dtype=torch.int64),
                       dist_reduce_fx="sum")
        self.add_state("num_windows", default=torch.zeros((), dtype=torch.int64), dist_reduce_fx="sum")

    def update(self, gt, pred, mask=None) -> None:  # type: ignore[override]
        gt, pred = _numpy(gt), _numpy(pred)
        if gt.shape != pred.shape:
            raise ValueError(f"ground truth {gt.shape} and forecast {pred.shape} differ in shape")
        if gt.ndim == 4:
            gt, pred = gt[None], pred[None]
            mask = None if mask is None else _numpy(mask)[None]
        elif mask is not None:
            mask = _numpy(mask)
        if gt.ndim != 5 or gt.shape[1] != self.num_future:
            raise ValueError(f"expected (B x) {self.num_future} x X x Y x Z labels, got {gt.shape}")
        if (mask is None) != (self.mask == "none"):
            raise ValueError(f"mask={self.mask!r}: " + ("give the ground truth's mask" if mask is None else
                                                        "no mask is applied, but one was given"))
        if mask is not None and mask.shape != gt.shape:
            raise ValueError(f"mask {mask.shape} does not fit the labels {gt.shape}")
        counts = np.zeros((self.num_future, occ3d.NUM_LABELS ** 2), np.int64)
        for t in range(self.num_future):
            g, p = gt[:, t].reshape(-1), pred[:, t].reshape(-1)
            if mask is not None:
                keep = mask[:, t].reshape(-1).astype(bool)
                g, p = g[keep], p[keep]
            for name, labels in (("ground truth", g), ("forecast", p)):
                if labels.size and (labels.min() < 0 or labels.max() >= occ3d.NUM_LABELS):
                    raise ValueError(f"{name} step {t}: labels must be 0..17, got {int(labels.max())}")
            counts[t] = np.bincount(g.astype(np.int64) * occ3d.NUM_LABELS + p, minlength=occ3d.NUM_LABELS ** 2)
        self.confusion += torch.from_numpy(counts.reshape(self.confusion.shape)).to(self.confusion.device)
        self.num_windows += gt.shape[0]

    def compute(self) -> dict[str, Any]:
        result = summarise(self.confusion.cpu().numpy(), self.class_mean, self.reported_steps)
        return {"protocol": "occ3d", "mask": self.mask, "mask_means": MASKS[self.mask],
                "windows": int(self.num_windows), **result}


def _numpy(array) -> np.ndarray:
    if hasattr(array, "detach"):
        array = array.detach().cpu().numpy()
    return np.asarray(array)


def class_ious(correct: np.ndarray, seen: np.ndarray, predicted: np.ndarray, class_mean: str) -> np.ndarray:
    """IoU per entry (float64, 0..1) of pooled counts; an entry never seen is 1 (``occworld``) or,
    with ``nanmean``, NaN when it is neither seen nor forecast."""
    union = seen + predicted - correct
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = correct / union
    if class_mean == "occworld":
        return np.where(seen == 0, 1.0, iou)
    return np.where(union == 0, np.nan, iou)


def summarise(confusion: np.ndarray, class_mean: str = "occworld",
              reported_steps: dict[int, float] | None = None) -> dict[str, Any]:
    """Pooled confusion matrices ``Nf x 18 x 18`` (rows ground truth, columns forecast) -> the
    result (percent; None where undefined): ``mIoU`` and ``IoU`` ({"1s", "2s", "3s", "mean"}),
    ``mIoU_per_step`` and ``IoU_per_step`` (lists over t = 1..Nf), ``per_class`` ({name: per step}),
    ``counts`` (``seen`` / ``correct`` / ``predicted``: Nf x 17, and ``occupied``: each Nf)."""
    confusion = np.asarray(confusion, np.int64)
    steps = occ3d.REPORTED_STEPS if reported_steps is None else reported_steps
    steps = {t: s for t, s in steps.items() if t < len(confusion)}
    scored = list(occ3d.SCORED_CLASSES)
    seen = confusion[:, scored, :].sum(axis=2)
    predicted = confusion[:, :, scored].sum(axis=1)
    correct = confusion[:, scored, scored]
    per_class = class_ious(correct, seen, predicted, class_mean)  # Nf x 17
    with np.errstate(invalid="ignore"):
        miou = np.nanmean(per_class, axis=1) if class_mean == "nanmean" else per_class.mean(axis=1)
    occupied_correct = confusion[:, :occ3d.FREE, :occ3d.FREE].sum(axis=(1, 2))
    occupied_seen = confusion[:, :occ3d.FREE, :].sum(axis=(1, 2))
    occupied_predicted = confusion[:, :, :occ3d.FREE].sum(axis=(1, 2))
    iou = class_ious(occupied_correct, occupied_seen, occupied_predicted, class_mean)

    def at_horizons(values: np.ndarray) -> dict[str, float | None]:
        chosen = {occ3d.horizon_key(s): _percent(values[t]) for t, s in steps.items()}
        picked = [chosen[occ3d.horizon_key(s)] for s in steps.values()]
        # (the sum of the percentages over their number, as OccWorld forms its "avg")
        chosen["mean"] = sum(picked) / len(picked) if picked and None not in picked else None
        return chosen

    return {
        "class_mean": class_mean, "class_mean_means": CLASS_MEANS[class_mean],
        "step_seconds": [(t + 1) * occ3d.FRAME_INTERVAL for t in range(len(confusion))],
        "reported_steps": {occ3d.horizon_key(s): t for t, s in steps.items()},
        "mIoU": at_horizons(miou), "IoU": at_horizons(iou),
        "mIoU_per_step": [_percent(v) for v in miou], "IoU_per_step": [_percent(v) for v in iou],
        "per_class": {occ3d.CLASS_NAMES[c]: [_percent(v) for v in per_class[:, i]] for i, c in enumerate(scored)},
        "counts": {"seen": seen.tolist(), "correct": correct.tolist(), "predicted": predicted.tolist(),
                   "occupied": {"seen": occupied_seen.tolist(), "correct": occupied_correct.tolist(),
                                "predicted": occupied_predicted.tolist()}},
    }


def _percent(value) -> float | None:
    value = float(value)
    return None if not np.isfinite(value) else 100.0 * value
