"""PowerBEV-3D's 2D -> 3D path against the originals run from mirrors: our instance post-processing
against PowerBEV's ``predict_instance_segmentation``, our lifting against the lifting statements
of the reference's ``eval_lifted_2d.py`` on the same PowerBEV output (voxel for voxel). Skipped
without the mirrors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pyquaternion import Quaternion
from reference import powerbev_harness as harness

from cam4docc import geometry
from cam4docc.config import GridConfig
from cam4docc.models.baselines.powerbev_instances import predict_instances
from cam4docc.models.baselines.powerbev_lifting import lift_frame

pytestmark = pytest.mark.skipif(harness.missing_mirrors() is not None, reason=str(harness.missing_mirrors()))

#: A nuScenes LIDAR_TOP calibration (scene-0061's): rotation (w, x, y, z) and translation in the ego frame.
LIDAR_ROTATION = Quaternion(0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817)
LIDAR_TRANSLATION = np.array([0.943713, 0.0, 1.84023])


def powerbev_like_output(seed: int, frames: int = 6, size: int = 200) -> dict:
    """BEV logits and backward flow of a few moving boxes: GMO logits high inside each box, the flow
    pointing from each cell to the box's centre one frame earlier, as a trained PowerBEV gives them."""
    g = torch.Generator().manual_seed(seed)
    logits = torch.zeros(1, frames, 2, size, size)
    logits[:, :, 0] = 3.0
    flow = torch.zeros(1, frames, 2, size, size)
    rows, cols = torch.meshgrid(torch.arange(size).float(), torch.arange(size).float(), indexing="ij")
    for _ in range(12):
        r, c = (float(v) for v in torch.randint(20, size - 30, (2,), generator=g))
        dr, dc = (float(v) for v in torch.randint(-3, 4, (2,), generator=g))
        length, width = (int(v) for v in torch.randint(3, 10, (2,), generator=g))
        for s in range(frames):
            r0, c0 = int(r + dr * s), int(c + dc * s)
            box = (slice(0, 1), slice(s, s + 1))
            logits[box + (1, slice(r0, r0 + length), slice(c0, c0 + width))] = 6.0 + torch.rand(length, width,
                                                                                                 generator=g)
            centre_r, centre_c = r0 - dr + (length - 1) / 2, c0 - dc + (width - 1) / 2
            region = (slice(r0, r0 + length), slice(c0, c0 + width))
            flow[0, s, 1][region] = centre_r - rows[region]
            flow[0, s, 0][region] = centre_c - cols[region]
    return {"segmentation": logits, "instance_flow": flow}


def test_instances_equal_powerbevs():
    ns = harness.load_powerbev()
    for seed in (0, 1, 2):
        output = powerbev_like_output(seed)
        theirs = ns.predict_instance_segmentation(dict(output), spatial_extent=(50.0, 50.0))
        ours = predict_instances(output["segmentation"], output["instance_flow"], 50.0)
        assert ours.shape == theirs.shape == (1, 6, 200, 200)
        assert int(theirs[:, 1].max()) >= 5  # instances were found: measured 11, 12, 12 of 12 boxes
        assert torch.equal(ours, theirs.long())


def test_lifting_equals_the_reference_voxel_for_voxel():
    """PowerBEV's own instances of a forecast, lifted by the reference's statements and by ours:
    the same voxels at every evaluated step t = 3..6 (its indices: t - 1 of PowerBEV's frames)."""
    ns = harness.load_powerbev()
    output = powerbev_like_output(3)
    instances = ns.predict_instance_segmentation(dict(output), spatial_extent=(50.0, 50.0))
    instances[0, 3, :2, :2] = 99  # cells at the range's corners too
    instances[0, 3, -2:, -2:] = 99
    grid = geometry.VoxelGrid.from_config(GridConfig())
    lidar_to_ego = np.vstack([np.hstack((LIDAR_ROTATION.rotation_matrix, LIDAR_TRANSLATION[:, None])), [0, 0, 0, 1]])
    lidar_from_ego = np.linalg.inv(lidar_to_ego)
    counts = []
    for t in range(3, 7):
        reference = harness.reference_lifting(instances, t, LIDAR_ROTATION, LIDAR_TRANSLATION)
        ours = lift_frame(instances[0, t - 1], lidar_from_ego, grid)
        dense = np.zeros(grid.shape)
        dense.reshape(-1)[ours["flat"]] = 1
        assert int((dense != reference).sum()) == 0
        counts.append(len(ours["flat"]))
    assert min(counts) > 10_000, counts  # measured 22,602 .. 23,333 GMO voxels per step
