import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from cam4docc.io import SparseFrames
from cam4docc.metrics import VPQ, MetricInputError, match_frame, sequence_panoptic_counts

SHAPE = (40, 4, 2)  # 320 voxels
A = set(range(0, 16))  # two 16-voxel objects
B = set(range(100, 116))
C = set(range(200, 216))


def instances(frames, shape=SHAPE) -> SparseFrames:
    """[{id: flat indices}] per frame -> SparseFrames with payload ``instance``."""
    out = []
    for objects in frames:
        index = np.array([v for voxels in objects.values() for v in voxels], np.int64)
        ids = np.array([i for i, voxels in objects.items() for _ in voxels], np.int32)
        out.append((index, {"instance": ids}))
    return SparseFrames.from_frames(shape, out)


def vpq_of(gt_frames, pred_frames, **options):
    metric = VPQ(num_future=len(gt_frames) - 1, **options)
    metric.update(instances(gt_frames), instances(pred_frames))
    return metric.compute()


def test_perfect_forecast_is_100_whatever_the_id_numbers():
    gt = [{1: A, 2: B}] * 5
    pred = [{7: A, 3: B}] * 5
    result = vpq_of(gt, pred)
    assert result["VPQ"] == pytest.approx(100.0)
    assert result["VPQ_per_step"] == pytest.approx([100.0] * 5)
    assert result["VPQ_counts"]["TP"] == [2] * 5


def test_id_swap_in_the_middle_costs_the_swapped_frame():
    # Predicted ids follow A and B, swap at t = 2 and keep the swap: FIERY's rule counts
    # the swap frame as FN + FP for both instances, later frames are consistent again.
    gt = [{1: A, 2: B}] * 5
    pred = [{5: A, 6: B}] * 2 + [{6: A, 5: B}] * 3
    result = vpq_of(gt, pred)
    assert result["VPQ_counts"]["TP"] == [2, 2, 0, 2, 2]
    assert result["VPQ_counts"]["FP"] == [0, 0, 2, 0, 0] and result["VPQ_counts"]["FN"] == [0, 0, 2, 0, 0]
    assert result["VPQ_per_step"] == pytest.approx([100, 100, 0, 100, 100])
    assert result["VPQ"] == pytest.approx(80.0)
    # Swapping back at t = 3 is a second inconsistency.
    pred_back = [{5: A, 6: B}] * 2 + [{6: A, 5: B}] + [{5: A, 6: B}] * 2
    assert vpq_of(gt, pred_back)["VPQ"] == pytest.approx(60.0)


def test_normalisations():
    gt = [{1: A, 2: B}] * 5
    pred = [{5: A, 6: B}] * 2 + [{6: A, 5: B}] * 3
    assert vpq_of(gt, pred, normalisation="mean")["VPQ"] == pytest.approx(400 / 5)
    assert vpq_of(gt, pred, normalisation="paper")["VPQ"] == pytest.approx(400 / 4)  # 1/Nf over Nf+1 terms
    assert vpq_of(gt, pred, normalisation="pooled")["VPQ"] == pytest.approx(100 * 8 / (8 + 1 + 1))
    with pytest.raises(ValueError, match="normalisation"):
        VPQ(4, normalisation="average")


def test_missed_instance_and_false_positive():
    gt = [{1: A, 2: B}] * 3
    missed = vpq_of(gt, [{1: A}] * 3)
    assert missed["VPQ"] == pytest.approx(100 / 1.5)
    assert missed["VPQ_counts"]["FN"] == [1, 1, 1] and missed["VPQ_counts"]["FP"] == [0, 0, 0]
    extra = vpq_of(gt, [{1: A, 2: B, 3: C}] * 3)
    assert extra["VPQ"] == pytest.approx(100 * 2 / 2.5)
    assert extra["VPQ_counts"]["FP"] == [1, 1, 1]


def test_threshold_and_partial_overlap():
    half = set(range(0, 6)) | set(range(40, 50))  # 6 of A's 16 voxels, 10 outside: IoU 6 / 26
    gt = [{1: A}] * 2
    pred = [{4: half}] * 2
    result = vpq_of(gt, pred, iou_threshold=0.2)
    assert result["VPQ"] == pytest.approx(100 * 6 / 26)
    strict = vpq_of(gt, pred, iou_threshold=0.3)
    assert strict["VPQ"] == 0.0 and strict["VPQ_counts"]["FP"] == [1, 1] and strict["VPQ_counts"]["FN"] == [1, 1]


def test_one_to_one_matching_below_half_iou():
    # Two predictions each cover half of A (IoU 0.5 minus a bit): both exceed 0.2, only one may match.
    left, right = set(range(0, 8)), set(range(8, 16))
    metric = VPQ(num_future=1, iou_threshold=0.2)
    metric.update(instances([{1: A}] * 2), instances([{1: left, 2: right}] * 2))
    result = metric.compute()
    assert result["VPQ_counts"]["TP"] == [1, 1] and result["VPQ_counts"]["FP"] == [1, 1]
    assert result["VPQ_counts"]["FN"] == [0, 0]


def test_consistency_both_also_checks_the_predicted_id():
    # Predicted id 9 follows A, A disappears, then id 9 is used for a new object B.
    gt = [{1: A}, {2: B}]
    pred = [{9: A}, {9: B}]
    assert vpq_of(gt, pred, consistency="gt")["VPQ"] == pytest.approx(100.0)
    both = vpq_of(gt, pred, consistency="both")
    assert both["VPQ_counts"]["TP"] == [1, 0] and both["VPQ_counts"]["FN"] == [0, 1]


def test_ignored_voxels_are_removed_from_predicted_instances():
    gt = instances([{1: A}] * 2)
    ignore = SparseFrames.from_frames(SHAPE, [(np.arange(16, 40), {})] * 2)
    pred = instances([{3: A | set(range(16, 40))}] * 2)  # spills over 24 ignored voxels
    metric = VPQ(num_future=1, iou_threshold=0.5)
    metric.update(gt, pred, ignore)
    assert metric.compute()["VPQ"] == pytest.approx(100.0)
    without = VPQ(num_future=1, iou_threshold=0.5)
    without.update(gt, pred)
    assert without.compute()["VPQ"] == 0.0


def test_empty_scene_is_undefined_and_errors_are_clear():
    result = vpq_of([{}] * 3, [{}] * 3)
    assert result["VPQ"] is None and result["VPQ_per_step"] == [None] * 3
    assert vpq_of([{}] * 3, [{1: A}] * 3)["VPQ"] == 0.0  # only false positives
    with pytest.raises(MetricInputError, match="instance"):
        VPQ(1).update(
            instances([{1: A}] * 2), SparseFrames.from_frames(SHAPE, [(np.array([1]), {"label": np.ones(1)})] * 2)
        )
    with pytest.raises(MetricInputError, match="frames"):
        VPQ(2).update(instances([{1: A}] * 2), instances([{1: A}] * 2))


def dense_match(gt_ids: np.ndarray, pred_ids: np.ndarray, threshold: float):
    """Slow reference: IoU of every (gt, pred) pair from dense masks, then optimal assignment."""
    gts, preds = [g for g in np.unique(gt_ids) if g], [p for p in np.unique(pred_ids) if p]
    iou = np.zeros((len(gts), len(preds)))
    for i, g in enumerate(gts):
        for j, p in enumerate(preds):
            inter = np.sum((gt_ids == g) & (pred_ids == p))
            iou[i, j] = inter / np.sum((gt_ids == g) | (pred_ids == p))
    weight = np.where(iou > threshold, iou, 0)
    rows, cols = linear_sum_assignment(weight, maximize=True)
    keep = weight[rows, cols] > 0
    return {(gts[r], preds[c]): weight[r, c] for r, c in zip(rows[keep], cols[keep])}


@pytest.mark.parametrize("min_query", [0, 10**9])  # blocked lookup / binary search
def test_sparse_matching_matches_dense_reference(monkeypatch, min_query):
    from cam4docc.metrics import counts

    monkeypatch.setattr(counts, "SCRATCH_MIN_QUERY", min_query)
    rng = np.random.default_rng(3)
    for trial in range(8):
        gt = np.zeros(320, np.int64)
        pred = np.zeros(320, np.int64)
        for ids, array in ((rng.permutation(9)[:4] + 1, gt), (rng.permutation(50)[:5] + 1, pred)):
            for i in ids:
                start = rng.integers(0, 300)
                array[start : start + rng.integers(3, 20)] = i
        threshold = 0.2 if trial % 2 else 0.5
        gt_index, pred_index = np.flatnonzero(gt), np.flatnonzero(pred)
        matched_gt, matched_pred, iou, num_gt, num_pred = match_frame(
            gt_index, gt[gt_index], pred_index, pred[pred_index] * (10**7 if trial == 7 else 1), threshold
        )
        if trial == 7:  # huge predicted ids take the np.unique path
            matched_pred = matched_pred // 10**7
        reference = dense_match(gt, pred, threshold)
        assert num_gt == len(set(gt[gt > 0])) and num_pred == len(set(pred[pred > 0]))
        assert sum(iou) == pytest.approx(sum(reference.values()))
        if threshold >= 0.5:  # unique candidates: the very same pairs
            assert dict(zip(zip(matched_gt.tolist(), matched_pred.tolist()), iou.tolist())) == pytest.approx(reference)


def test_counts_function_and_bad_ids():
    counts = sequence_panoptic_counts(instances([{1: A}] * 2), instances([{2: A}] * 2))
    np.testing.assert_allclose(counts, [[1, 1], [1, 1], [0, 0], [0, 0]])
    negative = SparseFrames.from_frames(SHAPE, [(np.array([1]), {"instance": np.array([-1])})] * 2)
    with pytest.raises(MetricInputError, match="negative"):
        sequence_panoptic_counts(instances([{1: A}] * 2), negative)


def test_dense_update_with_ignore_labels():
    gt = np.zeros((2,) + SHAPE, np.int64)
    gt.reshape(2, -1)[:, :16] = 1
    pred = np.zeros_like(gt)
    pred.reshape(2, -1)[:, :40] = 4
    labels = np.zeros_like(gt, dtype=np.uint8)
    labels.reshape(2, -1)[:, 16:40] = 255
    metric = VPQ(num_future=1, iou_threshold=0.5)
    metric.update_dense(gt, pred, gt_labels=labels)
    assert metric.compute()["VPQ"] == pytest.approx(100.0)
