import numpy as np
import pytest

from cam4docc.io import FREE, GMO, GSO, IGNORE, SparseFrames
from cam4docc.metrics import MetricInputError, OccupancyIoU, future_mean, occupancy_counts, weighted_future_mean
from cam4docc.metrics.counts import occupancy_counts_dense, values_at

SHAPE = (6, 5, 4)  # 120 voxels


def sparse(dense: np.ndarray) -> SparseFrames:
    """Dense T x X x Y x Z labels -> SparseFrames with payload ``label`` (FREE not stored)."""
    return SparseFrames.from_dense(dense.astype(np.uint8), "label", FREE)


def frames_from_sets(sets_per_frame, shape=SHAPE):
    """[{label: flat indices}] per frame -> dense T x X x Y x Z uint8."""
    dense = np.zeros((len(sets_per_frame), int(np.prod(shape))), np.uint8)
    for t, sets in enumerate(sets_per_frame):
        for label, flat in sets.items():
            dense[t, list(flat)] = label
    return dense.reshape((len(sets_per_frame),) + shape)


def test_hand_computed_iou_and_weighted_iou():
    gt = frames_from_sets([{GMO: {0, 1, 2, 3}}, {GMO: {10, 11, 12, 13}}, {GMO: {20, 21, 22, 23}}])
    pred = frames_from_sets([{GMO: {2, 3, 4, 5}}, {GMO: {10, 11}}, {GMO: {20, 21, 22, 23}}])
    metric = OccupancyIoU(task=1, num_future=2)
    metric.update(sparse(gt), sparse(pred))
    result = metric.compute()
    # t0: 2 / 6; t1: 2 / 4; t2: 4 / 4
    assert result["IoU_c"]["GMO"] == pytest.approx(100 / 3)
    assert result["IoU_per_step"]["GMO"] == pytest.approx([50.0, 100.0])
    assert result["IoU_f"]["GMO"] == pytest.approx(75.0)
    assert result["wIoU_f"]["GMO"] == pytest.approx(100 * 0.5 * (0.5 + (0.5 + 1.0) / 2))
    assert result["IoU_f"]["mean"] == result["IoU_f"]["GMO"]
    assert result["counts"]["GMO"] == {"intersection": [2, 2, 4], "predicted": [4, 2, 4], "gt": [4, 4, 4]}
    assert result["undefined"] == 0 and result["sequences"] == 1 and result["task"] == 1


def test_weighted_formula_four_steps():
    # (1/4) [0.4 + (0.4+0.3)/2 + (0.4+0.3+0.2)/3 + (0.4+0.3+0.2+0.1)/4] = 1.3 / 4
    per_step = np.array([0.9, 0.4, 0.3, 0.2, 0.1])
    assert weighted_future_mean(per_step) == pytest.approx(0.325)
    assert future_mean(per_step) == pytest.approx(0.25)
    assert np.isnan(weighted_future_mean(np.array([0.9, 0.4, np.nan, 0.2, 0.1])))


def test_counts_are_pooled_over_the_dataset_not_averaged():
    metric = OccupancyIoU(task=1, num_future=1)
    a = frames_from_sets([{GMO: {0}}, {GMO: {0}}])  # IoU 1 on its own
    b_gt = frames_from_sets([{GMO: {5}}, {GMO: {5}}])
    b_pred = frames_from_sets([{GMO: {6, 7}}, {GMO: {6, 7}}])  # IoU 0 on its own, union 3
    metric.update(sparse(a), sparse(a))
    metric.update(sparse(b_gt), sparse(b_pred))
    assert metric.compute()["IoU_c"]["GMO"] == pytest.approx(25.0)  # 1 / 4, not (100 + 0) / 2


def test_ignored_voxels_are_removed_from_prediction_too():
    gt = frames_from_sets([{GMO: {0, 1}, IGNORE: {2, 3}, GSO: {9}}] * 2)
    pred = frames_from_sets([{GMO: {0, 1, 2, 3}, GSO: {3, 9}}] * 2)
    pred[:, 0, 0, 3] = GSO  # flat 3 -> GSO prediction on an ignored voxel
    counts = occupancy_counts(sparse(gt), sparse(pred), (GMO, GSO))
    assert counts[:, 0, 0].tolist() == [2, 2, 2]  # GMO: the two predicted-on-ignore voxels vanish
    assert counts[:, 1, 0].tolist() == [1, 1, 1]
    result = OccupancyIoU(3, 1)
    result.update(sparse(gt), sparse(pred))
    assert result.compute()["IoU_c"] == {"GMO": 100.0, "GSO": 100.0, "mean": 100.0}


@pytest.mark.parametrize("task", [1, 2, 3, 4])
def test_ground_truth_as_prediction_gives_100_and_empty_gives_0(task):
    rng = np.random.default_rng(task)
    choices = np.array([FREE, GMO, GSO, IGNORE] if task in (3, 4) else [FREE, GMO, IGNORE], np.uint8)
    gt = rng.choice(choices, size=(5,) + SHAPE, p=None)
    perfect = np.where(gt == IGNORE, FREE, gt)
    metric = OccupancyIoU(task, num_future=4)
    metric.update(sparse(gt), sparse(perfect))
    result = metric.compute()
    for key in ("IoU_c", "IoU_f", "wIoU_f"):
        assert all(v == pytest.approx(100.0) for v in result[key].values())
    empty = OccupancyIoU(task, num_future=4)
    empty.update(sparse(gt), sparse(np.zeros_like(gt)))
    result = empty.compute()
    for key in ("IoU_c", "IoU_f", "wIoU_f"):
        assert all(v == 0.0 for v in result[key].values())


def test_shifted_box_gives_known_overlap():
    shape = (32, 32, 8)
    box = np.zeros((2,) + shape, np.uint8)
    box[:, 4:14, 5:11, 2:6] = GMO  # 10 x 6 x 4 voxels
    shifted = np.zeros_like(box)
    shifted[:, 7:17, 5:11, 2:6] = GMO  # the same box 3 voxels along +x
    metric = OccupancyIoU(1, 1)
    metric.update(sparse(box), sparse(shifted))
    # overlap 7 x 6 x 4, union 13 x 6 x 4
    assert metric.compute()["IoU_c"]["GMO"] == pytest.approx(100 * 7 / 13)


def test_absent_class_is_undefined_not_zero():
    gt = frames_from_sets([{GMO: {0, 1}}, {GMO: {4}}, {}])  # GSO never present; GMO absent at t2
    metric = OccupancyIoU(3, 2)
    metric.update(sparse(gt), sparse(gt))
    result = metric.compute()
    assert result["IoU_c"] == {"GMO": 100.0, "GSO": None, "mean": None}
    assert result["IoU_per_step"]["GMO"] == [100.0, None]
    assert result["IoU_f"]["GMO"] is None and result["wIoU_f"]["GSO"] is None
    assert result["undefined"] == 4  # GSO at t = 0, 1, 2 and GMO at t = 2
    with pytest.warns(UserWarning, match="before the ``update``"):
        assert OccupancyIoU(1, 2).compute()["IoU_c"]["GMO"] is None  # nothing seen at all: no crash


def test_sparse_counts_match_dense_reference():
    rng = np.random.default_rng(7)
    for trial in range(6):
        shape = tuple(rng.integers(1, 9, 3).tolist())
        gt = rng.choice(np.array([0, 1, 2, 255], np.uint8), size=(3,) + shape, p=[0.55, 0.2, 0.15, 0.1])
        pred = rng.choice(np.array([0, 1, 2, 7], np.uint8), size=(3,) + shape, p=[0.5, 0.25, 0.2, 0.05])
        if trial == 0:
            pred[:] = 0  # empty prediction
        if trial == 1:
            gt[:] = 0  # empty scene
        fast = occupancy_counts(sparse(gt), sparse(pred), (GMO, GSO))
        np.testing.assert_array_equal(fast, occupancy_counts_dense(gt, pred, (GMO, GSO)))


def test_mismatched_inputs_are_clear_errors():
    gt = sparse(np.zeros((3,) + SHAPE, np.uint8))
    with pytest.raises(MetricInputError, match="shape"):
        OccupancyIoU(1, 2).update(gt, sparse(np.zeros((3, 6, 5, 3), np.uint8)))
    with pytest.raises(MetricInputError, match="frame"):
        OccupancyIoU(1, 2).update(gt, sparse(np.zeros((2,) + SHAPE, np.uint8)))
    with pytest.raises(MetricInputError, match="frames"):
        OccupancyIoU(1, 3).update(gt, gt)
    duplicate = SparseFrames.from_frames(SHAPE, [(np.array([3, 3]), {"label": np.array([1, 1], np.uint8)})] * 3)
    with pytest.raises(MetricInputError, match="increasing"):
        OccupancyIoU(1, 2).update(gt, duplicate)
    outside = SparseFrames.from_frames(SHAPE, [(np.array([120]), {"label": np.array([1], np.uint8)})] * 3)
    with pytest.raises(MetricInputError, match="outside"):
        OccupancyIoU(1, 2).update(gt, outside)
    with pytest.raises(ValueError, match="task"):
        OccupancyIoU(5, 2)
    with pytest.raises(ValueError, match="num_future"):
        OccupancyIoU(1, 0)


@pytest.mark.parametrize("block", [64, 1 << 18])
def test_values_at_blocked_and_binary_search_agree(monkeypatch, block):
    from cam4docc.metrics import counts

    monkeypatch.setattr(counts, "SCRATCH_BLOCK", block)
    monkeypatch.setattr(counts, "_SCRATCH", __import__("threading").local())  # a scratch of this block size
    rng = np.random.default_rng(5)
    num_voxels = 4000
    for _trial in range(6):  # one scratch across trials: a lookup that left values behind would fail the next
        index = np.sort(rng.choice(num_voxels, rng.integers(0, 600), replace=False))
        query = np.sort(rng.choice(num_voxels, rng.integers(0, 600), replace=False))
        values = rng.integers(1, 256, len(index)).astype(np.uint8)
        dense = np.zeros(num_voxels, np.uint8)
        dense[index] = values
        monkeypatch.setattr(counts, "SCRATCH_MIN_QUERY", 0)
        blocked = values_at(index, values, query, 0)
        monkeypatch.setattr(counts, "SCRATCH_MIN_QUERY", 10**9)
        search = values_at(index, values, query, 0)
        np.testing.assert_array_equal(blocked, dense[query])
        np.testing.assert_array_equal(search, dense[query])
        wide = values_at(index, values.astype(np.int64), query, -1)
        np.testing.assert_array_equal(wide, np.where(np.isin(query, index), dense[query], -1))


def test_dense_batches_numpy_or_torch_match_sparse_updates():
    import torch

    rng = np.random.default_rng(9)
    gt = rng.choice(np.array([0, 1, 2, 255], np.uint8), size=(2, 3) + SHAPE)
    pred = rng.choice(np.array([0, 1, 2], np.uint8), size=(2, 3) + SHAPE)
    sparse_metric, dense_metric = OccupancyIoU(4, 2), OccupancyIoU(4, 2)
    for b in range(2):
        sparse_metric.update(sparse(gt[b]), sparse(pred[b]))
    dense_metric.update_dense(torch.from_numpy(gt), torch.from_numpy(pred))
    assert dense_metric.compute() == sparse_metric.compute()
    with pytest.raises(MetricInputError, match="batch"):
        OccupancyIoU(4, 2).update_dense(gt, pred[:1])
    with pytest.raises(MetricInputError, match="T x X x Y x Z"):
        OccupancyIoU(4, 2).update_dense(gt[0, 0], pred[0, 0])
