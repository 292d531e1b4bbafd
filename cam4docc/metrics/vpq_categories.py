"""3D VPQ per GMO category (labels of the eight categories, ``build.gmo_classes=eight``; the
reference's V1.2).

Panoptic quality is a per-class measure: an instance belongs to one category, and a predicted
instance can only match a ground-truth instance of its own category. The category of an
instance (ground truth or forecast) is the most common category among the labels of its voxels
over every frame of the sequence (ties: the lower category id), so that a tracked id keeps one
category; an instance none of whose voxels carries a category is in no category. Per category
c the counts are ``metrics.vpq.sequence_panoptic_counts`` of the instances of category c alone,
with FIERY's temporal consistency as there; they pool over the dataset like the class-agnostic
counts, and ``summarise_vpq_categories`` gives each category's VPQ and their mean.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cam4docc.io.sparse import SparseFrames
from cam4docc.metrics.counts import to_percent, values_at
from cam4docc.metrics.vpq import combine_steps, sequence_panoptic_counts


def instance_categories(instances: SparseFrames, categories: int, labels: SparseFrames | None = None
                        ) -> dict[int, int]:
    """{instance id: category 1..``categories``} of the payload ``instance`` of ``instances``
    (see the module docstring). The labels are ``labels``' payload ``label`` at the instances'
    voxels, or ``instances``' own ``label`` (a forecast carries both) when ``labels`` is None."""
    ids, label = [], []
    for t in range(instances.num_frames):
        index, values = instances.frame(t)
        ids.append(values["instance"].astype(np.int64))
        if labels is None:
            label.append(values["label"].astype(np.int64))
        else:
            label_index, label_values = labels.frame(t)
            label.append(values_at(label_index, label_values["label"], index, 0).astype(np.int64))
    ids, label = np.concatenate(ids), np.concatenate(label)
    keep = (ids > 0) & (label >= 1) & (label <= categories)
    if not keep.any():
        return {}
    present, rank = np.unique(ids[keep], return_inverse=True)
    votes = np.bincount(rank * (categories + 1) + label[keep], minlength=len(present) * (categories + 1))
    best = votes.reshape(len(present), categories + 1).argmax(axis=1)  # (argmax: the first, lower id, of a tie)
    return dict(zip(present.tolist(), best.tolist()))


def of_category(instances: SparseFrames, category_of: dict[int, int], category: int) -> SparseFrames:
    """The voxels of ``instances`` whose instance is of ``category``, payload ``instance``."""
    chosen = np.asarray([i for i, c in category_of.items() if c == category], np.int64)
    return instances.select(np.isin(instances.values["instance"], chosen), ("instance",))


def panoptic_counts_per_category(gt_instances: SparseFrames, gt_labels: SparseFrames, pred: SparseFrames,
                                 categories: int, ignore: SparseFrames | None = None, iou_threshold: float = 0.2,
                                 consistency: str = "gt") -> np.ndarray:
    """Per-category panoptic counts of one sequence: float64 ``categories x 4 x T`` (row c - 1:
    category c; [sum of TP IoUs, TP, FP, FN] as ``sequence_panoptic_counts``).

    gt_instances: payload ``instance``; gt_labels: payload ``label`` (eight-class ids) at least
    at every instance voxel; pred: the forecast's instance voxels with payloads ``instance`` and
    ``label``; ignore: the ground truth's ignored voxels (removed from the forecast)."""
    gt_of = instance_categories(gt_instances, categories, gt_labels)
    pred_of = instance_categories(pred, categories)
    return np.stack([
        sequence_panoptic_counts(of_category(gt_instances, gt_of, c), of_category(pred, pred_of, c), ignore,
                                 iou_threshold, consistency)
        for c in range(1, categories + 1)
    ])


def summarise_vpq_categories(counts: np.ndarray, names: list[str], normalisation: str) -> dict[str, Any]:
    """Pooled ``categories x 4 x T`` counts -> ``VPQ_per_category``: {name: VPQ percent or None
    (no instance of the category in ground truth or forecast)}, ``mean`` over the defined
    categories; ``VPQ_per_category_step``: {name: [VPQ_t, ...]}."""
    per_category, per_step = {}, {}
    for name, (iou_sum, tp, fp, fn) in zip(names, counts):
        total, steps = combine_steps(iou_sum, tp, fp, fn, normalisation)
        per_category[name], per_step[name] = to_percent(total), [to_percent(v) for v in steps]
    defined = [v for v in per_category.values() if v is not None]
    per_category["mean"] = float(np.mean(defined)) if defined else None
    return {"VPQ_per_category": per_category, "VPQ_per_category_step": per_step}
