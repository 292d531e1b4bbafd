"""Eval of eight GMO classes (V1.2, ``build.gmo_classes=eight``): forecasts of ids 1..9, scored per
category (IoU_c, IoU_f, IoU~_f, their mean over the defined categories, GSO) and as the union of the
eight (the one-class GMO, so V1.1 numbers stay comparable)."""

import json

import numpy as np
import pytest
from test_build_eight_classes import build_one_and_eight_class_roots
from test_build_labels import GRID

from cam4docc import io
from cam4docc.cli import main
from cam4docc.engine.evaluate import EvaluationError, evaluate, evaluate_methods
from cam4docc.engine.reference import predict_reference
from cam4docc.metrics import OccupancyIoU
from cam4docc.metrics.occupancy import one_class_view
from cam4docc.tasks import GMO_CATEGORIES, TASKS, category_id, get_task

CATEGORIES = set(GMO_CATEGORIES)


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    """The tiny world of test_build_eight_classes (a box of each category, static) built as one and
    as eight GMO classes: {mode: (root, sequence_id)}."""
    return build_one_and_eight_class_roots(tmp_path_factory.mktemp("eight_eval"))


def _present_categories(root, sequence_id, task):
    labels = io.read_labels(root, sequence_id, task, "eight")
    return {GMO_CATEGORIES[c - 1] for c in np.unique(labels).tolist() if 1 <= c <= 8}


@pytest.mark.parametrize("task", TASKS)
def test_static_oracle_scores_100_for_every_category_present(roots, tmp_path, task):
    root, sequence_id = roots["eight"]
    predict_reference(root, tmp_path / "pred", "static-oracle", task, progress=False)
    writer = io.predictions.read_writer(tmp_path / "pred")
    assert writer["gmo_classes"] == "eight" and writer["classes"] == list(get_task(task, "eight").class_names)
    stored = io.read_sparse_prediction(tmp_path / "pred", sequence_id)
    assert set(np.unique(stored.values["label"]).tolist()) - {9} <= set(range(1, 9))
    result = evaluate(root, tmp_path / "pred", task, progress=False)
    present = _present_categories(root, sequence_id, task)
    assert len(present) >= 6
    assert result["gmo_classes"] == "eight" and result["classes"] == list(get_task(task, "eight").class_names)
    for key in ("IoU_c", "IoU_f", "wIoU_f"):
        for name in present | {"mean", "GMO"} | ({"GSO"} if task in (3, 4) else set()):
            assert result[key][name] == pytest.approx(100.0), (key, name)
        for name in CATEGORIES - present:  # absent from ground truth and forecast: undefined
            assert result[key][name] is None
        assert result["one_class"][key]["GMO"] == pytest.approx(100.0)
        assert set(result["one_class"][key]) == {"GMO", "mean"} | ({"GSO"} if task in (3, 4) else set())
    assert result["motion_gain"]["GMO"] == pytest.approx(1.0)
    # the union is exactly the one-class root's score of the same forecast joined
    one_root, _ = roots["one"]
    joined = tmp_path / "joined"
    io.predictions.claim_folder(joined, {"method": "test", **io.predictions.forecast_fields(task, GRID)})
    io.write_sparse_prediction(joined, sequence_id, one_class_view(stored))
    one = evaluate(one_root, joined, task, progress=False)
    assert "gmo_classes" not in one
    for key in ("IoU_c", "IoU_f", "wIoU_f", "IoU_per_step"):
        assert result["one_class"][key] == one[key]
    assert result["counts"]["GMO"] == one["counts"]["GMO"]
    # a one-class forecast on the eight-class root is scored against its labels' union (V1.1)
    on_eight = evaluate(root, joined, task, progress=False)
    assert "gmo_classes" not in on_eight and on_eight["IoU_c"] == one["IoU_c"]
    both = evaluate_methods(root, {"eight": tmp_path / "pred", "one": joined}, task, progress=False)
    assert both["one"]["IoU_f"] == one["IoU_f"] and both["eight"]["IoU_f"] == result["IoU_f"]


def test_a_swapped_category_scores_0_on_both_and_100_on_the_union(roots, tmp_path):
    root, sequence_id = roots["eight"]
    predict_reference(root, tmp_path / "oracle", "static-oracle", 1, progress=False)
    forecast = io.read_sparse_prediction(tmp_path / "oracle", sequence_id)
    label = forecast.values["label"].copy()
    car, bus = category_id("car"), category_id("bus")
    label[forecast.values["label"] == car], label[forecast.values["label"] == bus] = bus, car
    swapped = io.SparseFrames(forecast.shape, forecast.offsets, forecast.index, {"label": label})
    io.predictions.claim_folder(tmp_path / "swapped", {"method": "test", **io.predictions.forecast_fields(
        1, GRID, "eight")})
    io.write_sparse_prediction(tmp_path / "swapped", sequence_id, swapped)
    result = evaluate(root, tmp_path / "swapped", 1, progress=False)
    present = _present_categories(root, sequence_id, 1)
    for key in ("IoU_c", "IoU_f", "wIoU_f"):
        assert result[key]["car"] == 0.0 and result[key]["bus"] == 0.0
        for name in present - {"car", "bus"}:
            assert result[key][name] == pytest.approx(100.0)
        assert result[key]["GMO"] == pytest.approx(100.0)
        assert result[key]["mean"] == pytest.approx(100.0 * (len(present) - 2) / len(present))
    # the CLI: per-category rows named in the table, the same names in the JSON
    out = tmp_path / "result.json"
    assert main(["eval", "--data", str(root), "--pred", str(tmp_path / "swapped"), "--task", "1", "--split", "all",
                 "--json", str(out), "--no-progress", "--allow-partial"]) == 0
    stored = json.loads(out.read_text())
    assert set(stored["IoU_c"]) == CATEGORIES | {"mean", "GMO"} and stored["IoU_c"]["car"] == 0.0
    assert stored["classes"] == list(GMO_CATEGORIES) and stored["counts"]["car"]["gt"][0] > 0


def test_eval_prints_per_category_rows(roots, tmp_path, capsys):
    root, _ = roots["eight"]
    predict_reference(root, tmp_path / "pred", "static-oracle", 3, progress=False)
    assert main(["eval", "--data", str(root), "--pred", str(tmp_path / "pred"), "--task", "3", "--split", "all",
                 "--no-progress", "--allow-partial"]) == 0
    printed = capsys.readouterr().out
    assert "per GMO category" in printed
    for name in ("car", "pedestrian", "GSO", "mean (categories)", "GMO (union)"):
        assert any(f" {name} |" in line for line in printed.splitlines()), name


def test_labels_of_eight_classes_need_a_writer_of_them(roots, tmp_path):
    root, sequence_id = roots["eight"]
    frames = io.SparseFrames.from_frames(GRID.shape, [(np.array([5]), {"label": np.array([7], np.uint8)})] * 5)
    io.predictions.claim_folder(tmp_path / "one", {"method": "test", **io.predictions.forecast_fields(1, GRID)})
    with pytest.raises(ValueError, match=r"labels \[7\] are not forecast classes \(1 GMO, 2 GSO\)"):
        io.write_sparse_prediction(tmp_path / "one", sequence_id, frames)
    io.predictions.claim_folder(tmp_path / "eight", {"method": "test", **io.predictions.forecast_fields(
        1, GRID, "eight")})
    io.write_sparse_prediction(tmp_path / "eight", sequence_id, frames)
    assert io.read_sparse_prediction(tmp_path / "eight", sequence_id).values["label"].tolist() == [7] * 5
    with pytest.raises(io.LabelFormatError, match="not forecast classes"):
        io.read_sparse_prediction(tmp_path / "eight", sequence_id, gmo_classes="one")
    one_root, _ = roots["one"]
    with pytest.raises(EvaluationError, match="forecasts of the eight GMO classes; the built root has one-class"):
        evaluate(one_root, tmp_path / "eight", 1, progress=False)


def test_metric_object_scores_eight_class_outputs_per_category():
    """What validation runs (``engine.module``: ``val_iou`` with ``data.gmo_classes``)."""
    metric = OccupancyIoU(3, 2, gmo_classes="eight")
    gt = np.zeros((3, 4, 4, 2), np.uint8)
    gt[:, 0, 0, 0], gt[:, 1, 1, 0], gt[:, 2, 2, 0], gt[:, 3, 3, 1] = 3, 8, 9, 255
    pred = gt.copy()
    pred[:, 3, 3, 1] = 0
    pred[:, 1, 1, 0] = 3  # the pedestrian forecast as a car
    metric.update_dense(gt, pred)
    result = metric.compute()
    assert result["IoU_c"]["car"] == 50.0 and result["IoU_c"]["pedestrian"] == 0.0 and result["IoU_c"]["GSO"] == 100
    assert result["IoU_c"]["GMO"] == 100.0 and result["IoU_c"]["mean"] == 25.0 and result["IoU_c"]["bus"] is None
    assert result["one_class"]["IoU_c"] == {"GMO": 100.0, "GSO": 100.0, "mean": 100.0}


def test_vpq_per_category(roots, tmp_path, capsys):
    """The static oracle's instances are their ground truth's: VPQ 100 per present category and on
    the union; with car and bus swapped (ids kept) those two score 0, the union still 100."""
    root, sequence_id = roots["eight"]
    predict_reference(root, tmp_path / "oracle", "static-oracle", 1, progress=False)
    result = evaluate(root, tmp_path / "oracle", 1, progress=False, vpq=True)
    present = _present_categories(root, sequence_id, 1)
    assert result["VPQ"] == pytest.approx(100.0) and set(result["VPQ_per_category"]) == CATEGORIES | {"mean"}
    for name in GMO_CATEGORIES:
        assert result["VPQ_per_category"][name] == (pytest.approx(100.0) if name in present else None), name
    forecast = io.read_sparse_prediction(tmp_path / "oracle", sequence_id, ("instance",))
    label = forecast.values["label"].copy()
    car, bus = category_id("car"), category_id("bus")
    label[forecast.values["label"] == car], label[forecast.values["label"] == bus] = bus, car
    swapped = io.SparseFrames(forecast.shape, forecast.offsets, forecast.index, {**forecast.values, "label": label})
    io.predictions.claim_folder(tmp_path / "swapped", {"method": "test", **io.predictions.forecast_fields(
        1, GRID, "eight")})
    io.write_sparse_prediction(tmp_path / "swapped", sequence_id, swapped)
    result = evaluate(root, tmp_path / "swapped", 1, progress=False, vpq=True)
    assert {"car", "bus"} <= present and result["VPQ"] == pytest.approx(100.0)
    per_category = result["VPQ_per_category"]
    assert per_category["car"] == 0.0 and per_category["bus"] == 0.0
    assert all(per_category[name] == pytest.approx(100.0) for name in present - {"car", "bus"})
    assert per_category["mean"] == pytest.approx(100.0 * (len(present) - 2) / len(present))
    assert main(["eval", "--data", str(root), "--pred", str(tmp_path / "swapped"), "--task", "1", "--split", "all",
                 "--vpq", "--no-progress", "--allow-partial"]) == 0
    lines = [line.split("|") for line in capsys.readouterr().out.splitlines() if line.startswith("| forecast |")]
    rows = {cells[2].strip(): cells[6].strip() for cells in lines if len(cells) == 8}  # approach, class, 3 IoUs, VPQ
    assert rows["car"] == "0.00" and rows["bus"] == "0.00" and rows["GMO (union)"] == "100.00"
    assert all(rows[name] == ("100.00" if name in present - {"car", "bus"} else "n/a")
               for name in CATEGORIES - {"car", "bus"})
