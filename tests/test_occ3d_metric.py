"""The Occ3D forecasting metric against OccWorld's own ``multi_step_MeanIou`` (run from a mirror),
its variants, and its merging across processes."""

from __future__ import annotations

import numpy as np
import pytest
from reference import occworld_harness

from cam4docc import occ3d
from cam4docc.metrics.occ3d import Occ3DForecastIoU

NUM_FUTURE = 6
#: Both metrics take any grid; a smaller one than Occ3D's keeps their per-class torch loop quick.
SHAPE = (64, 64, 16)


def random_windows(count: int, seed: int = 0, absent: int = 5):
    """Windows of ground truth (mostly free, some classes in blobs, class ``absent`` never), a
    forecast that keeps most voxels and shifts or relabels the rest, and a camera mask."""
    rng = np.random.default_rng(seed)
    windows = []
    for _ in range(count):
        gt = np.full((NUM_FUTURE, *SHAPE), occ3d.FREE, np.uint8)
        occupied = rng.random(gt.shape) < 0.08
        labels = rng.integers(0, 17, gt.shape)
        labels[labels == absent] = 4
        gt[occupied] = labels[occupied]
        pred = np.roll(gt, rng.integers(-2, 3), axis=1)
        flip = rng.random(gt.shape) < 0.03
        pred[flip] = rng.integers(0, 18, int(flip.sum()))
        mask = rng.random(gt.shape) < 0.6
        windows.append((gt, pred.astype(np.uint8), mask))
    return windows


def our_lines(result: dict) -> list[str]:
    """Our result written as OccWorld's metric logs its own (``'%s : %.2f%%'``)."""
    lines = []
    for name, per_class, key in (("sem", result["per_class"], "mIoU_per_step"),
                                 ("vox", {"occupied": result["IoU_per_step"]}, "IoU_per_step")):
        for t in range(NUM_FUTURE):
            lines.append(f"per class iou {name} at time {t}:")
            lines += ["%s : %.2f%%" % (label, values[t]) for label, values in per_class.items()]
            lines.append(f"mIoU {name} at time {t}: %.2f%%" % result[key][t])
    return lines


def score(windows, mask: str = "none", class_mean: str = "occworld") -> dict:
    metric = Occ3DForecastIoU(NUM_FUTURE, class_mean=class_mean, mask=mask)
    for gt, pred, camera in windows:
        metric.update(gt, pred, camera if mask != "none" else None)
    return metric.compute()


@pytest.mark.parametrize("mask", ["none", "camera"])
def test_agrees_with_occworld_to_every_printed_digit(mask):
    reason = occworld_harness.missing_mirror()
    if reason:
        pytest.skip(reason)
    windows = random_windows(3)
    ours = score(windows, mask)
    theirs = occworld_harness.occworld_scores([(g, p, m if mask == "camera" else None) for g, p, m in windows])
    assert our_lines(ours) == theirs["lines"]  # every per-class, per-step line they print
    # their IoUs are float32 quotients: measured |diff| <= 7e-7 points (3 seeds x 2 masks), atol 1e-4: x140 margin
    assert np.allclose(ours["mIoU_per_step"], theirs["mIoU"], atol=1e-4)
    assert np.allclose(ours["IoU_per_step"], theirs["IoU"], atol=1e-4)
    assert f"{ours['mIoU']['mean']:.2f}" == f"{theirs['mIoU_avg']:.2f}"
    assert f"{ours['IoU']['mean']:.2f}" == f"{theirs['IoU_avg']:.2f}"
    assert ours["per_class"]["construction_vehicle"] == [100.0] * NUM_FUTURE  # never seen: IoU 1, as theirs
    assert ours["mask"] == mask and ours["class_mean"] == "occworld"


def test_nanmean_is_occ3d_histogram_formula():
    windows = random_windows(2, seed=3)
    ours = score(windows, "camera", "nanmean")
    for t in range(NUM_FUTURE):  # Occ3D's own form: one histogram, diag / (rows + columns - diag), np.nanmean
        hist = np.zeros((18, 18))
        for gt, pred, mask in windows:
            g, p = gt[t][mask[t]].astype(int), pred[t][mask[t]].astype(int)
            hist += np.bincount(18 * g + p, minlength=324).reshape(18, 18)
        with np.errstate(invalid="ignore"):
            iou = np.diag(hist) / (hist.sum(1) + hist.sum(0) - np.diag(hist))
        assert ours["mIoU_per_step"][t] == pytest.approx(100 * np.nanmean(iou[:17]), abs=1e-9)
    # class 5 is neither seen nor forecast at some steps only where no flip hit it: NaN there, dropped
    assert None in ours["per_class"]["construction_vehicle"] or min(ours["per_class"]["construction_vehicle"]) == 0


def test_reports_one_two_three_seconds_and_their_mean():
    result = score(random_windows(1, seed=1))
    assert result["reported_steps"] == {"1s": 1, "2s": 3, "3s": 5}
    assert result["step_seconds"] == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    steps = result["mIoU_per_step"]
    assert result["mIoU"]["1s"] == steps[1] and result["mIoU"]["3s"] == steps[5]
    assert result["mIoU"]["mean"] == pytest.approx((steps[1] + steps[3] + steps[5]) / 3, abs=1e-12)
    assert result["windows"] == 1 and len(result["counts"]["seen"]) == NUM_FUTURE


def test_perfect_and_empty_forecasts():
    (gt, _, mask), = random_windows(1, seed=2)
    perfect = score([(gt, gt, mask)])
    assert perfect["mIoU"]["mean"] == pytest.approx(100.0) and perfect["IoU"]["mean"] == pytest.approx(100.0)
    empty = score([(gt, np.full_like(gt, occ3d.FREE), mask)])
    assert empty["IoU"]["mean"] == 0.0
    # only the never-seen class 5 scores (IoU 1 of 17 classes)
    assert empty["mIoU"]["mean"] == pytest.approx(100 / 17)


def test_merges_across_processes_like_one():
    windows = random_windows(4, seed=4)
    whole = Occ3DForecastIoU(NUM_FUTURE, mask="camera")
    first, second = Occ3DForecastIoU(NUM_FUTURE, mask="camera"), Occ3DForecastIoU(NUM_FUTURE, mask="camera")
    for i, (gt, pred, mask) in enumerate(windows):
        whole.update(gt, pred, mask)
        (first if i % 2 else second).update(gt, pred, mask)
    first.merge_state(second)  # what torchmetrics' sync does with the summed states of each process
    assert first.compute() == whole.compute()


def test_bad_input_fails_loudly():
    (gt, pred, mask), = random_windows(1)
    metric = Occ3DForecastIoU(NUM_FUTURE, mask="camera")
    with pytest.raises(ValueError, match="give the ground truth's mask"):
        metric.update(gt, pred)
    with pytest.raises(ValueError, match="differ in shape"):
        metric.update(gt, pred[:5], mask)
    with pytest.raises(ValueError, match="labels must be 0..17"):
        metric.update(gt, np.full_like(pred, 18), mask)
    with pytest.raises(ValueError, match="class_mean must be one of"):
        Occ3DForecastIoU(class_mean="mean")
