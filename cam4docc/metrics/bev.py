"""PowerBEV's own BEV metrics (``powerbev/metrics.py``, FIERY's ``fiery/metrics.py``), streaming and
mergeable across processes: ``BEVIoU`` and ``BEVPanoptic`` (VPQ), written for our package.

Both take the frames PowerBEV scores (its ``[:, 1:]``: t = 0..Nf of its outputs t = -1..Nf) and
pool over every frame and sample, keeping the per-frame counts for the horizons too:

- ``BEVIoU``: per class (0 background, 1 GMO / PowerBEV's "dynamic") true / false positives and
  false negatives of the argmax segmentation; IoU = tp / (tp + fp + fn), 0 where a class is absent
  from both (PowerBEV's ``absent_score``). PowerBEV reports the GMO class (long setting: 39.3).
- ``BEVPanoptic``: per frame, a forecast instance and a ground-truth instance match when their
  IoU > 0.5 (unique at that threshold). Per sample a mapping ground-truth id -> forecast id follows
  the frames: a match whose ground-truth instance was matched to another forecast id before is
  a false negative and a false positive (and the mapping moves to the new id); other matches are
  true positives adding their IoU. Unmatched ground-truth instances of the frame are false
  negatives, unmatched forecast instances false positives. VPQ = sum IoU / max(TP + FP / 2 + FN / 2,
  1), SQ = sum IoU / max(TP, 1), RQ = TP / max(TP + FP / 2 + FN / 2, 1) (long setting: 33.8).
  Only the GMO class is counted (PowerBEV's background "stuff" PQ, which it prints but does not
  report, is left out). IoUs are exact (float64) where PowerBEV adds 1e-9 in float32.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torchmetrics import Metric

MATCH_IOU = 0.5
CLASS_NAMES = ("background", "GMO")


def _numpy(array) -> np.ndarray:
    if hasattr(array, "detach"):
        array = array.detach().cpu().numpy()
    return np.asarray(array)


def _frames(array, name: str, num_frames: int) -> np.ndarray:
    """``(B x) T x X x Y`` -> ``B x T x X x Y`` int64, T checked."""
    array = _numpy(array)
    if array.ndim == 3:
        array = array[None]
    if array.ndim != 4 or array.shape[1] != num_frames:
        raise ValueError(f"{name}: expected (B x) {num_frames} x X x Y, got {array.shape}")
    return array.astype(np.int64)


class BEVIoU(Metric):
    """``update(pred, gt)``: segmentations ``(B x) (Nf+1) x X x Y`` (0 background, 1 GMO; numpy or
    torch). ``compute()``: ``{"IoU": {"background", "GMO"}, "IoU_per_frame": {...: list over t =
    0..Nf}}`` in percent, pooled over every frame and sample."""

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(self, num_frames: int, **kwargs: Any):
        super().__init__(**kwargs)
        self.num_frames = int(num_frames)
        # frame x class x (tp, fp, fn)
        self.add_state("counts", default=torch.zeros((self.num_frames, 2, 3), dtype=torch.int64), dist_reduce_fx="sum")

    def update(self, pred, gt) -> None:  # type: ignore[override]
        pred, gt = _frames(pred, "forecast", self.num_frames), _frames(gt, "ground truth", self.num_frames)
        if pred.shape != gt.shape:
            raise ValueError(f"forecast {pred.shape} and ground truth {gt.shape} differ in shape")
        for name, values in (("forecast", pred), ("ground truth", gt)):
            if values.size and (values.min() < 0 or values.max() > 1):
                raise ValueError(f"{name}: BEV classes must be 0 (background) or 1 (GMO)")
        counts = np.zeros((self.num_frames, 2, 3), np.int64)
        for t in range(self.num_frames):
            joint = np.bincount((gt[:, t] * 2 + pred[:, t]).reshape(-1), minlength=4).reshape(2, 2)  # [gt, pred]
            for c in (0, 1):
                tp = joint[c, c]
                counts[t, c] = (tp, joint[:, c].sum() - tp, joint[c, :].sum() - tp)
        self.counts += torch.from_numpy(counts).to(self.counts.device)

    def compute(self) -> dict[str, Any]:
        counts = self.counts.cpu().numpy()
        return {"IoU": dict(zip(CLASS_NAMES, _ious(counts.sum(0)))),
                "IoU_per_frame": {name: [_ious(frame)[c] for frame in counts] for c, name in enumerate(CLASS_NAMES)}}


def _ious(counts: np.ndarray) -> list[float]:
    """``2 x (tp, fp, fn)`` -> IoU percent per class, 0 where the class is absent from both."""
    denominator = counts.sum(1)
    return [100.0 * float(c[0]) / float(d) if d else 0.0 for c, d in zip(counts, denominator)]


def frame_matches(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, set, set]:
    """One frame's instance ids ``X x Y`` -> the matches (IoU > 0.5) as (ground-truth ids,
    forecast ids, IoUs float64), in increasing (ground-truth, forecast) order, and the sets of
    ground-truth and forecast ids present."""
    gt_ids, pred_ids = np.unique(gt[gt > 0]), np.unique(pred[pred > 0])
    both = (gt > 0) & (pred > 0)
    if not both.any():
        empty = np.zeros(0, np.int64)
        return empty, empty, np.zeros(0), set(gt_ids.tolist()), set(pred_ids.tolist())
    pairs, intersection = np.unique(np.stack([gt[both], pred[both]]), axis=1, return_counts=True)
    area_gt = dict(zip(*np.unique(gt[gt > 0], return_counts=True)))
    area_pred = dict(zip(*np.unique(pred[pred > 0], return_counts=True)))
    union = np.array([area_gt[g] + area_pred[p] for g, p in pairs.T], np.int64) - intersection
    matched = 2 * intersection > union  # IoU > 0.5, exactly
    iou = intersection[matched] / union[matched].astype(np.float64)
    return pairs[0, matched], pairs[1, matched], iou, set(gt_ids.tolist()), set(pred_ids.tolist())


class BEVPanoptic(Metric):
    """``update(pred, gt)``: instance ids ``(B x) (Nf+1) x X x Y`` (0 none; numpy or torch), the
    frames of one sample in order. ``compute()``: ``{"VPQ", "SQ", "RQ"}`` percent, pooled, and
    ``VPQ_per_frame`` (list over t = 0..Nf) and the pooled counts."""

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(self, num_frames: int, **kwargs: Any):
        super().__init__(**kwargs)
        self.num_frames = int(num_frames)
        self.add_state("iou", default=torch.zeros(self.num_frames, dtype=torch.float64), dist_reduce_fx="sum")
        # frame x (tp, fp, fn)
        self.add_state("counts", default=torch.zeros((self.num_frames, 3), dtype=torch.int64), dist_reduce_fx="sum")

    def update(self, pred, gt) -> None:  # type: ignore[override]
        pred, gt = _frames(pred, "forecast", self.num_frames), _frames(gt, "ground truth", self.num_frames)
        if pred.shape != gt.shape:
            raise ValueError(f"forecast {pred.shape} and ground truth {gt.shape} differ in shape")
        if (pred.size and pred.min() < 0) or (gt.size and gt.min() < 0):
            raise ValueError("instance ids must be >= 0 (0: none)")
        iou_sums, counts = np.zeros(self.num_frames), np.zeros((self.num_frames, 3), np.int64)
        for b in range(gt.shape[0]):
            mapping: dict[int, int] = {}
            for t in range(self.num_frames):
                gt_matched, pred_matched, ious, gt_present, pred_present = frame_matches(pred[b, t], gt[b, t])
                for g, p, iou in zip(gt_matched.tolist(), pred_matched.tolist(), ious):
                    consistent = mapping.get(g, p) == p
                    mapping[g] = p
                    if consistent:
                        counts[t, 0] += 1
                        iou_sums[t] += iou
                    else:
                        counts[t, 1] += 1
                        counts[t, 2] += 1
                counts[t, 2] += len(gt_present - set(gt_matched.tolist()))
                counts[t, 1] += len(pred_present - set(pred_matched.tolist()))
        self.iou += torch.from_numpy(iou_sums).to(self.iou.device)
        self.counts += torch.from_numpy(counts).to(self.counts.device)

    def compute(self) -> dict[str, Any]:
        iou, counts = self.iou.cpu().numpy(), self.counts.cpu().numpy()
        pooled = panoptic_quality(iou.sum(), *counts.sum(0))
        per_frame = [panoptic_quality(i, *c)["VPQ"] for i, c in zip(iou, counts)]
        tp, fp, fn = (int(v) for v in counts.sum(0))
        return {**pooled, "VPQ_per_frame": per_frame, "counts": {"TP": tp, "FP": fp, "FN": fn}}


def panoptic_quality(iou: float, tp: int, fp: int, fn: int) -> dict[str, float]:
    """PowerBEV's ``PanopticMetric.compute`` of pooled counts, in percent."""
    denominator = max(tp + fp / 2 + fn / 2, 1.0)
    return {"VPQ": 100.0 * iou / denominator, "SQ": 100.0 * iou / max(tp, 1), "RQ": 100.0 * tp / denominator}
