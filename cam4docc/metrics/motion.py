"""Motion gain: did a forecaster learn motion, or only the present?

For any forecast, hold its own present (t = 0) still for t = 1..Nf and score that as well: the
*held* IoU_f. The motion gain is the forecast's IoU_f over the held IoU_f, per class:

    motion gain = IoU_f(forecast) / IoU_f(forecast's t = 0 frame copied to t = 1..Nf)

1.00: the future frames are worth exactly their present repeated (the static world, by
construction); < 1: the future frames are worse than the present held still; > 1: the forecast
moves things where they go. The held forecast is the same prediction file's frame 0, so it
costs no extra read. Written out in docs/protocol.md.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from cam4docc.io.sparse import SparseFrames
from cam4docc.metrics.counts import future_mean, iou_from_counts, occupancy_counts
from cam4docc.metrics.occupancy import CLASS_NAMES, MEAN, UNION, _defined_mean, class_names, to_percent
from cam4docc.tasks import EIGHT_GSO, GMO, GSO


def held_present(pred: SparseFrames) -> SparseFrames:
    """``pred`` with its t = 0 frame repeated for every frame t = 0..Nf (same grid, same payloads)."""
    present = pred.frame(0)
    return SparseFrames.concatenate(pred.shape, [present] * pred.num_frames)  # frame 0 is sorted already


def held_counts(gt: SparseFrames, pred: SparseFrames, classes: Sequence[int]) -> np.ndarray:
    """Confusion counts ``3 x C x T`` (int64; as ``occupancy_counts``) of the forecast's own
    present held still, against the ground truth ``gt`` of every frame."""
    return occupancy_counts(gt, held_present(pred), classes)


def motion_gain(future_iou: float | None, held_iou: float | None) -> float | None:
    """IoU_f over held IoU_f (a ratio, not percent); None when either is undefined or the held
    forecast scores 0 (nothing to compare against)."""
    if future_iou is None or held_iou is None or not np.isfinite(held_iou) or held_iou <= 0:
        return None
    return round(float(future_iou) / float(held_iou), 4)


def summarise_motion(classes: Sequence[int], forecast_counts: np.ndarray, present_counts: np.ndarray,
                     gmo_classes: str = "one", union_counts: tuple[np.ndarray, np.ndarray] | None = None
                     ) -> dict[str, Any]:
    """Pooled counts of the forecast and of its held present (each ``3 x C x (Nf + 1)``) ->
    ``{"held_IoU_f": {class name or "mean": percent}, "motion_gain": {name: ratio}}`` (None =
    undefined). The mean's gain is that of the class-mean IoU_f's. ``gmo_classes="eight"``:
    classes named by category, the mean over the defined categories (as ``summarise``), and,
    with ``union_counts`` (the one-class counts of forecast and held present), the union ``GMO``."""
    eight = gmo_classes == "eight"
    names = (class_names(classes, "eight") if eight else [CLASS_NAMES[c] for c in classes]) + [MEAN]
    categories = [i for i, c in enumerate(classes) if c < EIGHT_GSO]

    def per_class_future(counts: np.ndarray) -> list[float | None]:
        per_step = iou_from_counts(*counts)  # C x T
        if eight:
            future = future_mean(per_step)
            return [to_percent(v) for v in np.concatenate([future, [_defined_mean(future[categories])]])]
        per_step = np.concatenate([per_step, per_step.mean(axis=0, keepdims=True)])
        return [to_percent(v) for v in future_mean(per_step)]

    forecast, held = per_class_future(forecast_counts), per_class_future(present_counts)
    if eight and union_counts is not None:
        one_class = (GMO, GSO) if EIGHT_GSO in classes else (GMO,)
        union = summarise_motion(one_class, *union_counts)
        return {"held_IoU_f": dict(zip(names, held)) | {UNION: union["held_IoU_f"][UNION]},
                "motion_gain": {name: motion_gain(f, h) for name, f, h in zip(names, forecast, held)}
                | {UNION: union["motion_gain"][UNION]}}
    return {
        "held_IoU_f": dict(zip(names, held)),
        "motion_gain": {name: motion_gain(f, h) for name, f, h in zip(names, forecast, held)},
    }
