"""3D VPQ per GMO category (``metrics.vpq_categories``): an instance's category is the most common
of its voxels' over the sequence, and a forecast instance matches only ground truth of its own."""

import numpy as np
import pytest

from cam4docc.io.sparse import SparseFrames
from cam4docc.metrics.vpq import sequence_panoptic_counts
from cam4docc.metrics.vpq_categories import (
    instance_categories,
    panoptic_counts_per_category,
    summarise_vpq_categories,
)
from cam4docc.tasks import GMO_CATEGORIES, category_id

SHAPE = (8, 8, 2)
CAR, PEDESTRIAN, BICYCLE = category_id("car"), category_id("pedestrian"), category_id("bicycle")


def frames(per_frame: list[dict[int, tuple[list[int], int]]]) -> SparseFrames:
    """Frames from {instance id: (flat voxel indices, category label)} per frame."""
    out = []
    for objects in per_frame:
        index, ids, labels = [], [], []
        for instance, (voxels, label) in objects.items():
            index += voxels
            ids += [instance] * len(voxels)
            labels += [label] * len(voxels)
        order = np.argsort(index)
        out.append((np.asarray(index, np.int64)[order], {"instance": np.asarray(ids, np.int32)[order],
                                                         "label": np.asarray(labels, np.uint8)[order]}))
    return SparseFrames.from_frames(SHAPE, out)


def test_an_instance_takes_its_most_common_category_over_the_sequence():
    pred = frames([{1: ([0, 1], CAR), 2: ([10], BICYCLE)}, {1: ([0, 1, 2], PEDESTRIAN), 2: ([10], CAR)},
                   {1: ([0], CAR), 3: ([20], 0)}])
    # id 1: car 3 voxels, pedestrian 3: a tie goes to the lower id (car 3 < pedestrian 8); id 2: a
    # tie bicycle / car -> bicycle; id 3 carries no category: in none
    assert instance_categories(pred, 8) == {1: CAR, 2: BICYCLE}
    # the ground truth's come from its labels at the instance voxels
    gt_instances = frames([{5: ([3, 4], 0)}])
    labels = frames([{0: ([3, 4, 7], PEDESTRIAN)}])
    assert instance_categories(gt_instances, 8, labels) == {5: PEDESTRIAN}
    assert instance_categories(frames([{}]), 8) == {}


def test_a_forecast_of_the_wrong_category_is_a_miss_in_both():
    gt = frames([{1: ([0, 1, 2, 3], CAR), 2: ([40, 41], PEDESTRIAN)}] * 3)
    pred = frames([{7: ([0, 1, 2, 3], CAR), 8: ([40, 41], BICYCLE)}] * 3)
    counts = panoptic_counts_per_category(gt, gt, pred, 8)
    assert counts.shape == (8, 4, 3)
    agnostic = sequence_panoptic_counts(gt, pred)
    assert agnostic[1].tolist() == [2, 2, 2]  # class-agnostic: both match
    car, pedestrian, bicycle = counts[CAR - 1], counts[PEDESTRIAN - 1], counts[BICYCLE - 1]
    assert car[0].tolist() == [1, 1, 1] and car[1].tolist() == [1, 1, 1] and not car[2:].any()
    assert pedestrian[3].tolist() == [1, 1, 1] and not pedestrian[:3].any()  # its object missed
    assert bicycle[2].tolist() == [1, 1, 1] and not bicycle[[0, 1, 3]].any()  # a bicycle that is not there
    others = [c - 1 for c in range(1, 9) if c not in (CAR, PEDESTRIAN, BICYCLE)]
    assert not counts[others].any()
    result = summarise_vpq_categories(counts, list(GMO_CATEGORIES), "mean")["VPQ_per_category"]
    assert result["car"] == 100.0 and result["pedestrian"] == 0.0 and result["bicycle"] == 0.0
    assert result["bus"] is None and result["mean"] == pytest.approx(100.0 / 3)


@pytest.mark.parametrize("seed", range(3))
def test_one_category_is_the_class_agnostic_count(seed):
    """The slow, obviously correct reference: when every instance is a car, the car row is the
    class-agnostic counts (matching, consistency and ignore included) and the others are zero."""
    rng = np.random.default_rng(seed)
    per_gt, per_pred = [], []
    for _ in range(4):
        gt_ids = rng.integers(0, 4, 128)
        pred_ids = np.where(rng.random(128) < 0.3, rng.integers(0, 5, 128), gt_ids)
        per_gt.append({int(i): (np.flatnonzero(gt_ids == i).tolist(), CAR) for i in np.unique(gt_ids) if i})
        per_pred.append({int(i): (np.flatnonzero(pred_ids == i).tolist(), CAR) for i in np.unique(pred_ids) if i})
    gt, pred = frames(per_gt), frames(per_pred)
    ignore = SparseFrames.from_frames(SHAPE, [(np.arange(60, 70), {"label": np.full(10, 255, np.uint8)})] * 4)
    counts = panoptic_counts_per_category(gt, gt, pred, 8, ignore, 0.2, "both")
    np.testing.assert_array_equal(counts[CAR - 1], sequence_panoptic_counts(gt, pred, ignore, 0.2, "both"))
    assert not np.delete(counts, CAR - 1, axis=0).any()
