"""Evaluation metrics of Cam4DOcc (docs/protocol.md): streaming, mergeable across processes.

- ``OccupancyIoU(task, num_future)``: IoU_c, IoU_f, the weighted IoU~_f (``wIoU_f``) and the
  IoU of every future step, per class (GMO, GSO) and their mean, pooled over the dataset.
- ``VPQ(num_future, iou_threshold=0.2)``: 3D video panoptic quality of instance forecasts.
"""

from cam4docc.metrics.counts import (
    MetricInputError,
    future_mean,
    iou_from_counts,
    occupancy_counts,
    weighted_future_mean,
)
from cam4docc.metrics.occupancy import OccupancyIoU, summarise
from cam4docc.metrics.vpq import NORMALISATIONS, VPQ, match_frame, sequence_panoptic_counts, summarise_vpq

__all__ = [
    "MetricInputError",
    "NORMALISATIONS",
    "OccupancyIoU",
    "VPQ",
    "future_mean",
    "iou_from_counts",
    "match_frame",
    "occupancy_counts",
    "sequence_panoptic_counts",
    "summarise",
    "summarise_vpq",
    "weighted_future_mean",
]
