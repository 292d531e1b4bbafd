import json

import numpy as np
import pytest

from cam4docc import io
from cam4docc.cli import main
from cam4docc.engine.evaluate import EvaluationError, evaluate, evaluate_methods
from cam4docc.geometry import VoxelGrid
from cam4docc.io.sparse import SparseFrames
from cam4docc.metrics import VPQ, OccupancyIoU
from cam4docc.viz.tables import evaluation_report

GRID = VoxelGrid((-2.0, -2.0, -1.0), (2.0, 2.0, 1.0), 0.2)  # 20 x 20 x 10
NUM_FUTURE = 2


def _meta(sequence_id, split):
    frame = io.FrameMeta(
        t=0,
        sample_token="s",
        timestamp=0,
        lidar_token="l",
        lidar_path="p",
        global_from_lidar=np.eye(4).tolist(),
        present_from_lidar=np.eye(4).tolist(),
        cameras=[],
    )
    return io.SequenceMeta(
        sequence_id=sequence_id, split=split, scene_token="tok", scene_name="scene", frames=[frame], instances=[]
    )


def _box(lo, hi):
    """Sorted flat indices of the voxel block lo <= index < hi (3 ints each)."""
    axes = [np.arange(a, b) for a, b in zip(lo, hi)]
    return GRID.flatten(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3))


def write_root(root, frame_interval=0.5, sequences=(("seq_a", "val"), ("seq_b", "val"), ("seq_c", "train")),
               centre=np.nan):
    """Each sequence: instance 1 = a 4 x 4 x 2 box moving +1 voxel in x per step; instance 2 static;
    fine labels: a GSO floor with one ignored voxel, GMO voxels inside instance 1's box."""
    io.write_index(
        root,
        io.DatasetIndex(
            grid=GRID,
            num_past=1,
            num_future=NUM_FUTURE,
            source="test",
            version="v",
            dataroot=".",
            has_fine=True,
            frame_interval=frame_interval,
        ),
    )
    floor = _box((0, 0, 0), (20, 20, 1))
    for sequence_id, split in sequences:
        gmo_frames, fine_frames = [], []
        for t in range(NUM_FUTURE + 1):
            one = _box((2 + t, 2, 3), (6 + t, 6, 5))
            two = _box((12, 12, 3), (15, 14, 6))
            index = np.concatenate([one, two])
            ids = np.concatenate([np.full(len(one), 1), np.full(len(two), 2)]).astype(np.uint16)
            gmo_frames.append((index, {"instance": ids}))
            fine_gmo = one[::2]
            cls = np.concatenate([np.full(len(floor), 11), np.full(len(fine_gmo), 4)]).astype(np.uint8)
            cls[0] = 255
            instance = np.concatenate([np.zeros(len(floor)), np.ones(len(fine_gmo))]).astype(np.uint16)
            fine_frames.append((np.concatenate([floor, fine_gmo]), {"cls": cls, "instance": instance}))
        centres = np.full((NUM_FUTURE + 2, 3, 3), centre, np.float32)
        io.write_sequence(
            root,
            _meta(sequence_id, split),
            SparseFrames.from_frames(GRID.shape, gmo_frames),
            centres,
            SparseFrames.from_frames(GRID.shape, fine_frames),
        )


def write_perfect(root, pred_dir, task, sequence_ids):
    for sequence_id in sequence_ids:
        labels = io.read_labels(root, sequence_id, task)
        instances = io.read_instances(root, sequence_id, task)
        io.write_prediction(pred_dir, sequence_id, np.where(labels == io.IGNORE, 0, labels), instances=instances * 3)


@pytest.mark.parametrize("task", [1, 2, 3, 4])
def test_perfect_predictions_score_100(tmp_path, task):
    write_root(tmp_path / "gt")
    write_perfect(tmp_path / "gt", tmp_path / "pred", task, ["seq_a", "seq_b"])
    result = evaluate(tmp_path / "gt", tmp_path / "pred", task, vpq=True, split="val", progress=False)
    assert result["sequences"] == 2 and result["missing"] == 0 and result["task"] == task
    assert result["horizons_s"] == [0.5, 1.0]
    for key in ("IoU_c", "IoU_f", "wIoU_f"):
        assert set(result[key]) == ({"GMO", "mean"} if task < 3 else {"GMO", "GSO", "mean"})
        assert all(v == pytest.approx(100.0) for v in result[key].values())
    assert result["VPQ"] == pytest.approx(100.0)
    table = evaluation_report({"forecast": result})
    assert "IoU~_f" in table and "0.5 s" in table and "1.0 s" in table and "VPQ" in table


def test_static_world_baseline_has_known_iou_and_cli_writes_json(tmp_path):
    """Copy the present GMO box to every future step: instance 1 (4 x 4 x 2 = 32 voxels) moved
    t voxels, overlap (4 - t) x 4 x 2; instance 2 (18 voxels) is static."""
    write_root(tmp_path / "gt", frame_interval=0.2)
    for sequence_id in ("seq_a", "seq_b", "seq_c"):
        present = io.read_labels(tmp_path / "gt", sequence_id, 1)[0]
        io.write_prediction(tmp_path / "pred", sequence_id, np.repeat(present[None], NUM_FUTURE + 1, axis=0))
    out = tmp_path / "result.json"
    code = main(
        [
            "eval",
            "--data",
            str(tmp_path / "gt"),
            "--pred",
            str(tmp_path / "pred"),
            "--task",
            "1",
            "--json",
            str(out),
            "--no-progress",
        ]
    )
    assert code == 0
    result = json.loads(out.read_text())
    step = [(24 + 18) / (40 + 18), (16 + 18) / (48 + 18)]  # intersection / union at t = 1, 2
    assert result["IoU_c"]["GMO"] == pytest.approx(100.0)
    assert result["IoU_per_step"]["GMO"] == pytest.approx([100 * s for s in step])
    assert result["IoU_f"]["mean"] == pytest.approx(100 * np.mean(step))
    assert result["wIoU_f"]["GMO"] == pytest.approx(100 * (step[0] + (step[0] + step[1]) / 2) / 2)
    assert result["horizons_s"] == [0.2, 0.4] and result["sequences"] == 2  # the default split: val
    assert result["config"]["task"] == 1 and result["config"]["split"] == "val" and result["IoU_f_mode"] == "mean"


def test_predict_then_eval_with_their_defaults_on_a_root_with_train_and_val(tmp_path):
    """The README's sequence: predict (default split val) then eval with no --split scores the same
    sequences; --split all asks for every split (here the train one has no forecast)."""
    write_root(tmp_path / "gt", centre=0.0)  # finite instance centres: a finite oracle flow
    assert main(["predict", "--reference", "static-oracle", "--data", str(tmp_path / "gt"),
                 "--out", str(tmp_path / "pred")]) == 0
    out = tmp_path / "r.json"
    assert main(["eval", "--data", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"), "--task", "1", "--vpq",
                 "--json", str(out), "--no-progress"]) == 0
    result = json.loads(out.read_text())
    assert result["sequences"] == 2 and result["missing"] == 0 and result["IoU_c"]["GMO"] == pytest.approx(100.0)
    assert main(["eval", "--data", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"), "--task", "1",
                 "--split", "all", "--no-progress"]) == 2  # seq_c (train) has no forecast


def test_iou_f_pooled_is_one_confusion_matrix_over_the_future_frames(tmp_path):
    write_root(tmp_path / "gt", frame_interval=0.2)
    for sequence_id in ("seq_a", "seq_b"):
        present = io.read_labels(tmp_path / "gt", sequence_id, 1)[0]
        io.write_prediction(tmp_path / "pred", sequence_id, np.repeat(present[None], NUM_FUTURE + 1, axis=0))
    mean = evaluate(tmp_path / "gt", tmp_path / "pred", 1, split="val", progress=False)
    pooled = evaluate(tmp_path / "gt", tmp_path / "pred", 1, split="val", iou_f="pooled", progress=False)
    counts = pooled["counts"]["GMO"]
    i, p, g = (np.sum(counts[k][1:]) for k in ("intersection", "predicted", "gt"))
    assert pooled["IoU_f"]["GMO"] == pytest.approx(100 * i / (p + g - i)) and pooled["IoU_f_mode"] == "pooled"
    assert pooled["IoU_f"]["GMO"] != pytest.approx(mean["IoU_f"]["GMO"])
    assert pooled["IoU_per_step"] == mean["IoU_per_step"] and pooled["wIoU_f"] == mean["wIoU_f"]
    with pytest.raises(EvaluationError, match="iou_f"):
        evaluate(tmp_path / "gt", tmp_path / "pred", 1, iou_f="median", progress=False)


def test_missing_prediction_names_the_sequence_or_counts_as_empty(tmp_path, capsys):
    write_root(tmp_path / "gt")
    write_perfect(tmp_path / "gt", tmp_path / "pred", 1, ["seq_a"])
    with pytest.raises(EvaluationError, match="seq_b"):
        evaluate(tmp_path / "gt", tmp_path / "pred", 1, split="val", progress=False)
    result = evaluate(tmp_path / "gt", tmp_path / "pred", 1, split="val", allow_missing=True, vpq=True, progress=False)
    assert result["missing"] == 1 and result["missing_ids"] == ["seq_b"] and result["sequences"] == 2
    assert result["IoU_c"]["GMO"] == pytest.approx(50.0)  # same GT in both, one empty
    assert "1 missing" in evaluation_report({"forecast": result})
    code = main(
        [
            "eval",
            "--data",
            str(tmp_path / "gt"),
            "--pred",
            str(tmp_path / "pred"),
            "--task",
            "1",
            "--split",
            "val",
            "--no-progress",
        ]
    )
    assert code == 2 and "seq_b" in capsys.readouterr().err


def test_shape_mismatch_and_missing_instances_name_the_sequence(tmp_path):
    write_root(tmp_path / "gt")
    io.write_prediction(tmp_path / "pred", "seq_a", np.zeros((NUM_FUTURE + 1, 20, 20, 8), np.uint8))
    with pytest.raises(EvaluationError, match="seq_a.*shape"):
        evaluate(tmp_path / "gt", tmp_path / "pred", 1, split="val", allow_missing=True, progress=False)
    io.write_prediction(tmp_path / "pred", "seq_a", np.zeros((NUM_FUTURE, 20, 20, 10), np.uint8))
    with pytest.raises(EvaluationError, match="seq_a.*frame"):
        evaluate(tmp_path / "gt", tmp_path / "pred", 1, split="val", allow_missing=True, progress=False)
    write_perfect(tmp_path / "gt", tmp_path / "pred", 1, ["seq_a"])
    io.write_prediction(tmp_path / "pred", "seq_a", io.read_labels(tmp_path / "gt", "seq_a", 1))  # no instances
    with pytest.raises(EvaluationError, match="seq_a.*instance"):
        evaluate(tmp_path / "gt", tmp_path / "pred", 1, vpq=True, split="val", allow_missing=True, progress=False)


def test_absent_class_is_reported_undefined(tmp_path):
    write_root(tmp_path / "gt")
    for sequence_id in ("seq_a", "seq_b", "seq_c"):
        gt = io.read_labels(tmp_path / "gt", sequence_id, 3)
        io.write_prediction(tmp_path / "pred", sequence_id, np.where(gt == io.GSO, 0, np.where(gt == 255, 0, gt)))
    result = evaluate(tmp_path / "gt", tmp_path / "pred", 3, progress=False)
    assert result["IoU_c"]["GSO"] == 0.0  # present in GT, never predicted: 0, not undefined
    # a root whose scenes have no GSO at all: undefined, shown as n/a, counted
    empty_root = tmp_path / "gt2"
    io.write_index(empty_root, io.read_index(tmp_path / "gt"))
    gmo = SparseFrames.from_frames(GRID.shape, [(np.array([5]), {"instance": np.array([1], np.uint16)})] * 3)
    fine = SparseFrames.from_frames(
        GRID.shape, [(np.zeros(0, np.int64), {"cls": np.zeros(0, np.uint8), "instance": np.zeros(0, np.uint16)})] * 3
    )
    io.write_sequence(empty_root, _meta("seq_e", "val"), gmo, np.full((4, 2, 3), np.nan, np.float32), fine)
    io.write_prediction(tmp_path / "pred2", "seq_e", io.read_labels(empty_root, "seq_e", 3))
    result = evaluate(empty_root, tmp_path / "pred2", 3, progress=False)
    assert result["IoU_c"] == {"GMO": 100.0, "GSO": None, "mean": None} and result["undefined"] == 3
    table = evaluation_report({"forecast": result})
    assert "n/a" in table and "3" in table.splitlines()[-1]


def test_bad_roots_are_clear_errors(tmp_path):
    with pytest.raises(io.LabelFormatError, match="index.json"):
        evaluate(tmp_path, tmp_path, 1, progress=False)
    write_root(tmp_path / "gt")
    with pytest.raises(EvaluationError, match="does not exist"):
        evaluate(tmp_path / "gt", tmp_path / "nope", 1, progress=False)
    with pytest.raises(EvaluationError, match="no sequences"):
        evaluate(tmp_path / "gt", tmp_path, 1, split="test", progress=False)


def test_workers_and_metric_objects_give_the_same_numbers(tmp_path):
    write_root(tmp_path / "gt")
    rng = np.random.default_rng(4)
    iou, vpq = OccupancyIoU(4, NUM_FUTURE), VPQ(NUM_FUTURE)
    for sequence_id in ("seq_a", "seq_b", "seq_c"):
        labels = io.read_labels(tmp_path / "gt", sequence_id, 4)
        noisy = np.where(
            rng.random(labels.shape) < 0.8, np.where(labels == 255, 0, labels), rng.integers(0, 3, labels.shape)
        )
        instances = io.read_instances(tmp_path / "gt", sequence_id, 4) * (noisy == 1)
        io.write_prediction(tmp_path / "pred", sequence_id, noisy.astype(np.uint8), instances=instances)
        gt = io.SequenceLabels(tmp_path / "gt", sequence_id)
        pred = io.read_sparse_prediction(tmp_path / "pred", sequence_id)
        iou.update(gt.sparse_labels(4), pred)
        ignore = SparseFrames.from_dense((labels == 255).astype(np.uint8), "ignored", 0)
        vpq.update(gt.sparse_instances(4), SparseFrames.from_dense(instances, "instance", 0), ignore)
    one = evaluate(tmp_path / "gt", tmp_path / "pred", 4, vpq=True, progress=False)
    two = evaluate(tmp_path / "gt", tmp_path / "pred", 4, vpq=True, progress=False, workers=2)
    assert {k: v for k, v in one.items() if k != "config"} == {k: v for k, v in two.items() if k != "config"}
    expected = iou.compute()
    for key in ("IoU_c", "IoU_f", "wIoU_f", "IoU_per_step", "counts", "undefined", "sequences"):
        assert one[key] == expected[key]
    assert one["VPQ"] == pytest.approx(vpq.compute()["VPQ"]) and one["VPQ"] < 100
    assert 0 < one["IoU_f"]["mean"] < 100


def test_several_methods_in_one_pass_score_as_each_alone(tmp_path):
    """``evaluate_methods`` reads each sequence's ground truth once for all the folders: the
    results are those of ``evaluate`` per folder, with or without workers."""
    write_root(tmp_path / "gt")
    rng = np.random.default_rng(7)
    for name in ("noisy", "perfect"):
        for sequence_id in ("seq_a", "seq_b", "seq_c"):
            labels = np.where(io.read_labels(tmp_path / "gt", sequence_id, 4) == 255, 0,
                              io.read_labels(tmp_path / "gt", sequence_id, 4))
            if name == "noisy":
                labels = np.where(rng.random(labels.shape) < 0.9, labels, rng.integers(0, 3, labels.shape))
            instances = io.read_instances(tmp_path / "gt", sequence_id, 4) * (labels == 1)
            io.write_prediction(tmp_path / name, sequence_id, labels.astype(np.uint8), instances=instances)
    folders = {"noisy": tmp_path / "noisy", "perfect": tmp_path / "perfect"}
    for workers in (1, 2):
        together = evaluate_methods(tmp_path / "gt", folders, 4, vpq=True, progress=False, workers=workers)
        assert list(together) == ["noisy", "perfect"]
        for name, folder in folders.items():
            assert together[name] == evaluate(tmp_path / "gt", folder, 4, vpq=True, progress=False, workers=workers)
    assert together["perfect"]["IoU_f"]["mean"] == pytest.approx(100.0)
    assert together["noisy"]["IoU_f"]["mean"] < 100
