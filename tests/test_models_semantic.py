"""Image-space class supervision (``model.semantic``): the targets against a slow numpy
reference, the loss by hand, the head's outputs and the lifted channels."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from test_models import random_batch, small_config

from cam4docc import geometry as geo
from cam4docc.config import ConfigError
from cam4docc.models import LossConfig, OCFNetLoss, build_loss, build_model
from cam4docc.models.losses import SEMANTIC_PUSH, semantic_targets

torch.set_num_threads(1)


def slow_semantic_targets(depth, intrinsics, lidar_from_camera, labels, grid, stride, ignore):
    """One feature cell at a time: the nearest point of the patch, on the cell's centre ray."""
    batch, cameras, height, width = depth.shape
    out = np.full((batch, cameras, height // stride, width // stride), ignore, np.int64)
    for b in range(batch):
        for n in range(cameras):
            k_inverse = np.linalg.inv(intrinsics[b, n])
            for i in range(height // stride):
                for j in range(width // stride):
                    patch = depth[b, n, i * stride:(i + 1) * stride, j * stride:(j + 1) * stride]
                    patch = patch[np.isfinite(patch) & (patch > 0)]
                    if patch.size == 0:
                        continue
                    u, v = j * stride + (stride - 1) / 2, i * stride + (stride - 1) / 2
                    point = k_inverse @ np.array([u, v, 1.0]) * (patch.min() + SEMANTIC_PUSH)
                    index = grid.point_to_index(geo.transform_points(lidar_from_camera[b, n], point[None]))
                    if grid.in_range(index)[0]:
                        out[b, n, i, j] = labels[b][tuple(index[0])]
    return out


def test_semantic_targets_match_the_slow_reference_with_no_points_nan_and_points_outside():
    cfg = small_config()
    grid = cfg.voxel_grid()
    batch = random_batch(cfg)
    generator = torch.Generator().manual_seed(3)
    height, width = cfg.image_size
    depth = torch.rand(1, 2, height, width, generator=generator) * 12  # some beyond the 6.4 m grid
    depth[torch.rand(depth.shape, generator=generator) < 0.7] = 0.0  # sparse, as LiDAR
    depth[0, 0, :8, :8] = float("nan")  # a patch with only non-finite values: no point
    labels = torch.randint(0, 2, (1, *grid.shape), generator=generator)
    labels[0, :2] = 255
    intrinsics, extrinsics = batch["intrinsics"][:, -1], batch["lidar_from_camera"][:, -1]
    fast = semantic_targets(depth, intrinsics, extrinsics, labels, grid, cfg.feature_stride, 255)
    slow = slow_semantic_targets(depth.numpy(), intrinsics.double().numpy(), extrinsics.double().numpy(),
                                 labels.numpy(), grid, cfg.feature_stride, 255)
    assert fast.shape == (1, 2, height // cfg.feature_stride, width // cfg.feature_stride)
    np.testing.assert_array_equal(fast.numpy(), slow)
    assert fast[0, 0, 0, 0] == 255
    assert {0, 1} <= set(np.unique(slow).tolist())  # the case exercises both classes and the ignore


def test_semantic_loss_is_the_class_weighted_mean_over_cells_with_a_target(monkeypatch):
    import cam4docc.models.losses as losses

    cfg = small_config(semantic="aux")
    loss = OCFNetLoss(LossConfig(class_weights=(1.0, 5.0)), cfg.depth_bins, cfg.voxel_grid())
    logits = torch.randn(1, 2, 2, 4, 6)
    target = torch.full((1, 2, 4, 6), 255)
    target[0, 0, 1, 2], target[0, 1, 3, 5] = 1, 0
    batch = {"depth": torch.zeros(1, 2, 32, 48), "intrinsics": torch.zeros(1, 1, 2, 3, 3),
             "lidar_from_camera": torch.zeros(1, 1, 2, 4, 4), "labels": torch.zeros(1, 1, 1, 1, 1)}
    monkeypatch.setattr(losses, "semantic_targets", lambda *args: target)
    nll = -F.log_softmax(logits, dim=2)
    expected = (5.0 * nll[0, 0, 1, 1, 2] + 1.0 * nll[0, 1, 0, 3, 5]) / 6.0
    torch.testing.assert_close(loss.semantic_loss(logits, batch), expected)
    monkeypatch.setattr(losses, "semantic_targets", lambda *args: torch.full_like(target, 255))
    assert loss.semantic_loss(logits, batch) == 0  # no cell with a target: 0, not NaN


@pytest.mark.parametrize("mode", ["aux", "lift"])
@pytest.mark.parametrize("name", ["ocfnet", "static_world", "bev_ocfnet"])
def test_semantic_head_outputs_train_and_lift_its_probabilities(name, mode):
    cfg = small_config(name=name, semantic=mode)
    assert cfg.lifted_channels == cfg.context_channels + (cfg.num_classes if mode == "lift" else 0)
    model, loss = build_model(cfg), build_loss(cfg)
    batch = random_batch(cfg)
    t_out = cfg.num_output_frames
    grid = cfg.voxel_grid()
    batch.update(depth=torch.rand(1, 2, *cfg.image_size) * 6, labels=torch.randint(0, 2, (1, t_out, *grid.shape)),
                 flow=torch.zeros(1, t_out, 3, *grid.shape), flow_mask=torch.zeros(1, t_out, *grid.shape, dtype=bool))
    outputs = model(batch)
    h, w = cfg.feature_size
    assert outputs["semantic_logits"].shape == (1, 2, cfg.num_classes, h, w)
    terms = loss(outputs, batch)
    assert terms["semantic"] > 0 and torch.isfinite(terms["total"])
    terms["total"].backward()
    assert model.lifting.semantic_head.weight.grad.abs().sum() > 0


def test_semantic_off_has_no_head_and_unknown_mode_fails():
    model = build_model(small_config())
    assert model.lifting.semantic_head is None and "semantic_logits" not in model(random_batch(small_config()))
    with pytest.raises(ConfigError, match="model.semantic"):
        small_config(semantic="segmentation")
