"""Eval's fast reading of a fine task (io.labels.read_fine_task_labels: no sort, no boxes, no
instance ids) and the count of unordered ground truth (metrics.kernels.count_unordered_frames)
give what the sorted path gives: the same voxels, labels and counts."""

import numpy as np
import pytest

from cam4docc import geometry, io
from cam4docc.engine.evaluate import evaluate
from cam4docc.io.fine import MOVABLE, FineFrame, FineLinks, frame_path, write_frame
from cam4docc.io.labels import read_fine_task_labels
from cam4docc.io.sparse import SparseFrames, UnorderedFrames
from cam4docc.metrics.counts import MetricInputError, occupancy_and_held_counts, occupancy_counts
from cam4docc.metrics.counts import _packed_scratch as packed_scratch
from cam4docc.metrics.kernels import packed_bits

GRID = geometry.VoxelGrid((-6.0, -6.0, -2.0), (6.0, 6.0, 2.0), 0.2)  # 60 x 60 x 20
NUM_FUTURE = 3


def _write_root(root, rng, sequences=2):
    """Key frames of random classes (static, movable with and without an instance, noise 0 and
    255) that the ego turns and drives between, linked by each sequence."""
    io.write_index(root, io.DatasetIndex(GRID, 1, NUM_FUTURE, "test", "v", ".", True, 0.5))
    classes = np.asarray([1, 4, 9, 11, 15, 0, 255], np.uint8)
    for k in range(sequences):
        names, transforms, instances = [], [], []
        for t in range(NUM_FUTURE + 1):
            flat = np.sort(rng.choice(GRID.num_voxels, 15_000, replace=False))
            cls = rng.choice(classes, len(flat))
            names.append(f"scene{k}_{t}")
            write_frame(frame_path(root, "val", names[-1]), FineFrame(GRID, flat, cls))
            ids = rng.integers(0, 4, int(MOVABLE[cls].sum())).astype(np.uint16)  # 0: no valid instance
            instances.append(ids)
            rotation = geometry.yaw_to_matrix(np.radians(7.3 * t)) @ geometry.quaternion_to_matrix(
                [np.cos(0.01 * t), np.sin(0.01 * t), 0.0, 0.0])
            transforms.append(geometry.make_transform(rotation, [0.913 * t, -0.37 * t, 0.05 * t]))
        gmo = SparseFrames.from_frames(GRID.shape, [(np.asarray([5 + t]), {"instance": np.ones(1, np.uint16)})
                                                    for t in range(NUM_FUTURE + 1)])
        meta = io.SequenceMeta(f"seq{k}", "val", "tok", "scene", [], [])
        io.write_sequence(root, meta, gmo, np.zeros((NUM_FUTURE + 2, 2, 3), np.float32),
                          FineLinks(names, np.stack(transforms), instances))


@pytest.mark.parametrize("task", [2, 4])
def test_fine_task_labels_are_the_sorted_labels_unordered(tmp_path, task):
    _write_root(tmp_path, np.random.default_rng(task))
    for sequence_id in ("seq0", "seq1"):
        unordered = read_fine_task_labels(tmp_path, sequence_id, task)
        expected = io.SequenceLabels(tmp_path, sequence_id).sparse_labels(task)
        assert unordered.index.dtype == np.int32 and unordered.num_frames == NUM_FUTURE + 1
        assert not all(np.all(np.diff(unordered.index[lo:hi]) > 0)  # (the moved frames really come unsorted)
                       for lo, hi in zip(unordered.offsets[:-1], unordered.offsets[1:]))
        ordered = unordered.sorted()
        np.testing.assert_array_equal(ordered.offsets, expected.offsets)
        np.testing.assert_array_equal(ordered.index, expected.index)
        np.testing.assert_array_equal(ordered.values["label"], expected.values["label"])
    with pytest.raises(ValueError, match="task 3"):
        read_fine_task_labels(tmp_path, "seq0", 3)


def _frames(rng, labels, num_frames=4, most=20_000, shape=(80, 70, 9)):
    frames = []
    for _ in range(num_frames):
        index = np.sort(rng.choice(int(np.prod(shape)), int(rng.integers(0, most)), replace=False))
        frames.append((index, {"label": rng.choice(np.asarray(labels, np.uint8), len(index))}))
    return SparseFrames.from_frames(shape, frames)


def _shuffled(frames: SparseFrames, rng) -> UnorderedFrames:
    parts = []
    for t in range(frames.num_frames):
        index, values = frames.frame(t)
        order = rng.permutation(len(index))
        parts.append((index[order], {"label": values["label"][order]}))
    return UnorderedFrames.concatenate(frames.shape, parts)


def test_unordered_counts_equal_the_sorted_counts():
    rng = np.random.default_rng(7)
    for _ in range(4):
        gt, pred = _frames(rng, [1, 2, 255, 3]), _frames(rng, [1, 2, 0, 255])
        unordered = _shuffled(gt, rng)
        for classes in ([1], [1, 2], [2, 1, 3], [1, 255, 1]):
            counts, held = occupancy_and_held_counts(gt, pred, classes)
            fast_counts, fast_held = occupancy_and_held_counts(unordered, pred, classes)
            np.testing.assert_array_equal(fast_counts, counts)
            np.testing.assert_array_equal(fast_held, held)
            np.testing.assert_array_equal(occupancy_counts(unordered, pred, classes), counts)
            scratch = packed_scratch(int(np.prod(gt.shape)), packed_bits(len(classes)))  # (the arrays just used)
            assert not any(packed.any() for packed in scratch)  # left zeroed for the next call
    many = list(range(1, 20))  # more classes than a byte packs: counted after a sort, the same
    gt, pred = _frames(rng, many), _frames(rng, many)
    np.testing.assert_array_equal(occupancy_counts(_shuffled(gt, rng), pred, many), occupancy_counts(gt, pred, many))


@pytest.mark.parametrize("bad_frame", [0, 2])
def test_unordered_counts_refuse_bad_predictions_and_stay_clean(bad_frame):
    rng = np.random.default_rng(3)
    gt, pred = _frames(rng, [1, 2]), _frames(rng, [1, 2], most=2000)
    num_voxels = int(np.prod(gt.shape))
    for bad, message in (([5, 5], "strictly increasing"), ([7, 4], "strictly increasing"),
                         ([-1, 4], "outside"), ([4, num_voxels], "outside")):
        frames = [pred.frame(t) for t in range(pred.num_frames)]
        before = frames[bad_frame][0]
        before = before[before < min(bad)][:50]  # sorted voxels first: the bad pair is found where it is
        frames[bad_frame] = (np.concatenate([before, bad]), {"label": np.ones(len(before) + 2, np.uint8)})
        broken = SparseFrames.concatenate(gt.shape, frames)
        for ground_truth in (gt, _shuffled(gt, rng)):
            with pytest.raises(MetricInputError, match=f"prediction frame {bad_frame}: .*{message}"):
                occupancy_and_held_counts(ground_truth, broken, [1, 2])
        assert not any(packed.any() for packed in packed_scratch(num_voxels, packed_bits(2)))
    outside = UnorderedFrames(gt.shape, np.asarray([0, 1, 1, 1, 1]), np.asarray([num_voxels], np.int32),
                              {"label": np.ones(1, np.uint8)})
    with pytest.raises(MetricInputError, match="ground truth: voxel index outside"):
        occupancy_counts(outside, pred, [1])


@pytest.mark.parametrize("task", [2, 4])
def test_evaluate_of_a_fine_task_equals_the_sorted_path(tmp_path, task):
    """The fast path (no VPQ) and the full one (VPQ: boxes, instances, sorted labels) count alike."""
    rng = np.random.default_rng(11)
    _write_root(tmp_path / "gt", rng)
    for sequence_id in ("seq0", "seq1"):
        labels = io.SequenceLabels(tmp_path / "gt", sequence_id).sparse_labels(task)
        frames = []
        for t in range(labels.num_frames):
            index, values = labels.frame(t)
            keep = rng.random(len(index)) < 0.7
            label = np.where(values["label"][keep] == io.IGNORE, io.GMO, values["label"][keep])
            noise = np.setdiff1d(rng.choice(GRID.num_voxels, 3000, replace=False), index)
            frame_index = np.concatenate([index[keep], noise])
            frame_label = np.concatenate([label, rng.choice(np.asarray([1, 2], np.uint8), len(noise))])
            frames.append((frame_index, {"label": frame_label.astype(np.uint8),
                                         "instance": np.ones(len(frame_index), np.int32)}))
        io.write_sparse_prediction(tmp_path / "pred", sequence_id, SparseFrames.from_frames(GRID.shape, frames))
    fast = evaluate(tmp_path / "gt", tmp_path / "pred", task, progress=False)
    full = evaluate(tmp_path / "gt", tmp_path / "pred", task, vpq=True, progress=False)
    assert fast["counts"] == full["counts"] and fast["counts"]
    for key in ("IoU_c", "IoU_f", "wIoU_f", "IoU_per_step", "held_IoU_f", "motion_gain"):
        assert fast[key] == full[key]


def test_unordered_counts_find_a_voxel_outside_before_the_disorder():
    """A frame that leaves the grid in its middle and is unsorted after: refused as outside."""
    rng = np.random.default_rng(4)
    gt, pred = _frames(rng, [1, 2]), _frames(rng, [1, 2], most=2000)
    num_voxels = int(np.prod(gt.shape))
    frames = [pred.frame(t) for t in range(pred.num_frames)]
    frames[1] = (np.asarray([3, num_voxels + 5, 4]), {"label": np.ones(3, np.uint8)})
    broken = SparseFrames.concatenate(gt.shape, frames)
    for ground_truth in (gt, _shuffled(gt, rng)):
        with pytest.raises(MetricInputError, match="prediction frame 1: .*outside"):
            occupancy_and_held_counts(ground_truth, broken, [1, 2])
    assert not any(packed.any() for packed in packed_scratch(num_voxels, packed_bits(2)))


def test_fine_task_labels_refuse_links_that_miss_instance_ids(tmp_path):
    _write_root(tmp_path, np.random.default_rng(2), sequences=1)
    path = tmp_path / "val" / "seq0.npz"
    with np.load(path) as npz:
        arrays = {key: npz[key] for key in npz.files}
    arrays["fine/instance"] = arrays["fine/instance"][:-1]
    arrays["fine/instance_offsets"][-1] -= 1  # the last frame lists one instance id fewer than its movable voxels
    np.savez_compressed(path, **arrays)
    for read in (lambda: read_fine_task_labels(tmp_path, "seq0", 4),
                 lambda: io.SequenceLabels(tmp_path, "seq0").sparse_labels(4)):
        with pytest.raises(io.LabelFormatError, match="seq0.*movable-class voxels"):
            read()
