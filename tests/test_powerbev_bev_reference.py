"""PowerBEV's BEV task side by side with its own code from the mirror (``reference.
powerbev_bev_harness``; skipped without ``CAM4DOCC_MIRRORS``): its ``IntersectionOverUnion`` and
``PanopticMetric`` give our ``BEVIoU`` / ``BEVPanoptic`` figures on the same forecasts, and its
dataset's label generation, run on the synthetic world through the nuScenes devkit, draws the BEV
instances our ``io.bev.bev_labels`` draws from the built boxes (``poses="powerbev"``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from reference import powerbev_harness

from cam4docc import io
from cam4docc.io import bev
from cam4docc.metrics.bev import BEVIoU, BEVPanoptic

pytestmark = pytest.mark.skipif(powerbev_harness.missing_mirrors() is not None,
                                reason=str(powerbev_harness.missing_mirrors()))


def moving_boxes(rng, frames: int, size: int = 48, count: int = 6) -> np.ndarray:
    """``frames x size x size`` instance ids of ``count`` rectangles moving at random velocities."""
    ids = np.zeros((frames, size, size), np.int64)
    start = rng.uniform(4, size - 10, (count, 2))
    velocity = rng.uniform(-2, 2, (count, 2))
    extent = rng.integers(2, 6, (count, 2))
    for t in range(frames):
        for k in range(count):
            r, c = np.round(start[k] + t * velocity[k]).astype(int)
            ids[t, max(r, 0):max(r + extent[k, 0], 0), max(c, 0):max(c + extent[k, 1], 0)] = k + 1
    return ids


def perturbed(rng, ids: np.ndarray) -> np.ndarray:
    """A forecast of ``ids``: shifted a cell now and then, ids swapped, one instance lost, blobs added."""
    pred = ids.copy()
    for t in range(len(pred)):
        if rng.random() < 0.5:
            pred[t] = np.roll(pred[t], 1, axis=int(rng.integers(0, 2)))
        if rng.random() < 0.3:
            a, b = rng.choice(np.arange(1, 7), 2, replace=False)
            pred[t] = np.where(pred[t] == a, b, np.where(pred[t] == b, a, pred[t]))
        r, c = rng.integers(0, 44, 2)
        pred[t, r:r + 3, c:c + 3] = 9 + t
    pred[pred == 3] = 0
    return pred


def test_bev_iou_and_vpq_equal_powerbevs_metrics():
    theirs = powerbev_bev_harness_metrics()
    rng = np.random.default_rng(0)
    for trial in range(3):
        gt = np.stack([moving_boxes(rng, 5) for _ in range(2)])
        pred = np.stack([perturbed(rng, g) for g in gt])
        iou, panoptic = BEVIoU(5), BEVPanoptic(5)
        iou.update(pred > 0, gt > 0)
        panoptic.update(pred, gt)
        their_iou, their_panoptic = theirs.IntersectionOverUnion(2), theirs.PanopticMetric(n_classes=2)
        their_iou.update(torch.from_numpy(pred > 0).long()[:, :, None], torch.from_numpy(gt > 0).long()[:, :, None])
        their_panoptic.update(torch.from_numpy(pred), torch.from_numpy(gt))
        ours, scores = iou.compute()["IoU"], their_iou.compute()
        assert [ours["background"], ours["GMO"]] == pytest.approx((100 * scores).tolist(), abs=1e-4)
        vpq, their_vpq = panoptic.compute(), their_panoptic.compute()
        for key, name in (("VPQ", "pq"), ("SQ", "sq"), ("RQ", "rq")):
            assert vpq[key] == pytest.approx(100 * float(their_vpq[name][1]), abs=1e-4), (trial, key)
        assert 0 < vpq["VPQ"] < 100 and vpq["counts"]["FP"] > 0  # the trial exercises matches and misses


def powerbev_bev_harness_metrics():
    from reference import powerbev_bev_harness

    return powerbev_bev_harness.powerbev_metrics()


@pytest.fixture(scope="module")
def frame_rule_world(mini_world, tmp_path_factory):
    """The mini world built on an 80 m grid of 0.8 m voxels with ``build.range_rule=frame`` (an
    instance keeps its boxes in the frames where it leaves the grid, as PowerBEV keeps them)."""
    from cam4docc.builder.config import BuildConfig
    from cam4docc.builder.runner import run_build
    from cam4docc.config import GridConfig
    from cam4docc.sources.nuscenes import NuScenesSource

    out = tmp_path_factory.mktemp("frame_rule_world")
    grid = GridConfig((-40.0, -40.0, -5.0), (40.0, 40.0, 3.0), 0.8)
    run_build(NuScenesSource(mini_world.dataroot, mini_world.version, mini_world.occupancy_root), out,
              BuildConfig(grid=grid, range_rule="frame"), workers=1, progress=False)
    return out


def test_bev_labels_equal_powerbevs_on_the_synthetic_world(mini_world, frame_rule_world):
    from nuscenes.nuscenes import NuScenes
    from reference import powerbev_bev_harness

    nusc = NuScenes(mini_world.version, str(mini_world.dataroot), verbose=False)
    bounds = ((-38.0, 38.0, 0.5), (-38.0, 38.0, 0.5))  # inside the 80 m grid with the LiDAR 0.94 m ahead
    index = io.read_index(frame_rule_world)
    drawn = 0
    for sequence_id in io.list_sequences(frame_rule_world):
        meta = io.read_meta(frame_rule_world, sequence_id)
        ours = bev.bev_labels(meta, *bounds, "nuscenes", np.eye(4), poses="powerbev")
        theirs, _ = powerbev_bev_harness.powerbev_instance_labels(
            nusc, [f.sample_token for f in sorted(meta.frames, key=lambda f: f.t)], *bounds, index.num_past + 1)
        theirs = theirs.numpy()
        for t in range(index.num_past, len(ours)):  # the frames scored: t = 0..Nf
            assert np.array_equal(ours[t] > 0, theirs[t] > 0), (sequence_id, t)
            pairs = np.unique(np.stack([ours[t][ours[t] > 0], theirs[t][theirs[t] > 0]]), axis=1)
            assert len(set(pairs[0])) == len(set(pairs[1])) == pairs.shape[1], (sequence_id, t)  # one id to one id
            drawn += pairs.shape[1]
    assert drawn > 100  # 184 instance-frames (10,063 cells) in the 4 sequences
