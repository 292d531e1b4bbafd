"""``model.lifting=sample`` (cam4docc.models.voxel_sampling): the grid_sample path checked against
a per-voxel loop that projects, interpolates and sums by hand."""

import math

import numpy as np
import pytest
import torch
from test_models import random_batch, small_config

from cam4docc.config import ConfigError
from cam4docc.models import build_model
from cam4docc.models.voxel_sampling import image_coordinates, voxel_heights


def test_voxel_heights_spread_points_through_each_voxel():
    cfg = small_config()
    grid = cfg.voxel_grid()
    centres = voxel_heights(grid)
    assert centres.shape == (math.prod(grid.shape), 3)
    size = grid.voxel_size
    assert torch.allclose(centres[0], torch.tensor(grid.lower) + size / 2)
    assert torch.allclose(centres[1], torch.tensor(grid.lower) + torch.tensor([0.5, 0.5, 1.5]) * size)  # z fastest
    spread = voxel_heights(grid, heights=4).view(-1, 4, 3)
    assert torch.allclose(spread.mean(dim=1), centres, atol=1e-5)
    assert torch.allclose(spread[:, :, 2].diff(dim=1), torch.full((len(centres), 3), size / 4), atol=1e-5)


def test_image_coordinates_match_a_pinhole_projection_and_mark_points_behind():
    intrinsics = torch.tensor([[[20.0, 0.0, 23.5], [0.0, 20.0, 15.5], [0.0, 0.0, 1.0]]])
    forward = torch.tensor([[[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0]]])
    points = torch.tensor([[4.0, 0.0, 0.5], [4.0, -1.0, 0.0], [-3.0, 0.0, 0.5]])  # axis, right-below, behind
    uv, depth = image_coordinates(points, intrinsics, forward, (32, 48))
    assert torch.allclose(depth[0], torch.tensor([4.0, 4.0, -3.0]))
    # u = 23.5 + 20 x / z, v = 15.5 + 20 y / z; normalised (u + 0.5) / W * 2 - 1
    assert torch.allclose(uv[0, 0], torch.tensor([0.0, 0.0]), atol=1e-6)
    assert torch.allclose(uv[0, 1], torch.tensor([(23.5 + 5 + 0.5) / 48 * 2 - 1, (15.5 + 2.5 + 0.5) / 32 * 2 - 1]))
    assert (uv[0, 2] == 2.0).all()


def bilinear(values: np.ndarray, x: float, y: float) -> np.ndarray:
    """``values`` C x h x w at cell coordinates (x, y) (cell centres at integers), zero outside."""
    out = np.zeros(values.shape[0])
    x0, y0 = math.floor(x), math.floor(y)
    for xi in (x0, x0 + 1):
        for yi in (y0, y0 + 1):
            if 0 <= xi < values.shape[2] and 0 <= yi < values.shape[1]:
                out += (1 - abs(x - xi)) * (1 - abs(y - yi)) * values[:, yi, xi]
    return out


def slow_sampling(cfg, depth_logits, context, classes, intrinsics, lidar_from_camera, num_volumes):
    """Per image and voxel: project by hand, bilinear context x trilinear depth probability, summed
    over each volume's cameras; then the ray classes (mean over the cameras that see the point)."""
    grid = cfg.voxel_grid()
    low, _, step = cfg.depth_bins
    stride = cfg.feature_stride
    height, width = cfg.image_size
    probabilities = depth_logits.softmax(1).numpy().astype(np.float64)
    features = torch.cat([context, classes.softmax(1)], dim=1).numpy().astype(np.float64)
    class_maps = classes.softmax(1).numpy().astype(np.float64)
    heights = cfg.ray_heights
    images, channels = features.shape[:2]
    per_volume = images // num_volumes
    lifted = np.zeros((num_volumes, channels, math.prod(grid.shape)))
    ray_sum = np.zeros((num_volumes, cfg.num_classes, heights, math.prod(grid.shape)))
    ray_count = np.zeros((num_volumes, 1, heights, math.prod(grid.shape)))
    index = 0
    for i, j, k in np.ndindex(*grid.shape):
        centre = np.asarray(grid.lower) + (np.array([i, j, k]) + 0.5) * grid.voxel_size
        for image in range(images):
            camera_from_lidar = np.linalg.inv(lidar_from_camera[image].numpy().astype(np.float64))
            K = intrinsics[image].numpy().astype(np.float64)
            for h in range(heights + 1):  # h = heights: the centre, with the depth weight
                point = centre.copy()
                if h < heights:
                    point[2] += ((h + 0.5) / heights - 0.5) * grid.voxel_size
                q = camera_from_lidar[:3, :3] @ point + camera_from_lidar[:3, 3]
                if q[2] <= 0.1:
                    continue
                u, v = (K @ q)[:2] / q[2]
                x, y = (u + 0.5) / stride - 0.5, (v + 0.5) / stride - 0.5  # feature-cell coordinates
                if h == heights:
                    bin_coordinate = (q[2] - low) / step - 0.5
                    b0 = math.floor(bin_coordinate)
                    weight = 0.0
                    for b in (b0, b0 + 1):
                        if 0 <= b < probabilities.shape[1]:
                            weight += (1 - abs(bin_coordinate - b)) * bilinear(probabilities[image, b:b + 1], x, y)[0]
                    lifted[image // per_volume, :, index] += bilinear(features[image], x, y) * weight
                else:
                    ray_sum[image // per_volume, :, h, index] += bilinear(class_maps[image], x, y)
                    if -0.5 <= u <= width - 0.5 and -0.5 <= v <= height - 0.5:
                        ray_count[image // per_volume, :, h, index] += 1
        index += 1
    rays = (ray_sum / np.maximum(ray_count, 1)).reshape(num_volumes, -1, ray_sum.shape[-1])
    return np.concatenate([lifted, rays], axis=1).reshape(num_volumes, -1, *grid.shape)


def test_sampling_matches_the_per_voxel_loop():
    cfg = small_config(lifting="sample", semantic="lift", ray_heights=2)
    torch.manual_seed(0)
    lifting = build_model(cfg).lifting
    batch = random_batch(cfg)
    intrinsics, lidar_from_camera = batch["intrinsics"][0, -1], batch["lidar_from_camera"][0, -1]
    images, (h, w) = len(intrinsics), (cfg.image_size[0] // cfg.feature_stride, cfg.image_size[1] // cfg.feature_stride)
    depth_logits = torch.randn(images, cfg.num_depth_bins, h, w) * 2
    context = torch.rand(images, cfg.context_channels, h, w)
    classes = torch.randn(images, cfg.num_classes, h, w)
    lifting.image_outputs = lambda *_: (depth_logits, context, {"depth_logits": depth_logits,
                                                                "semantic_logits": classes})
    volumes, outputs = lifting(torch.zeros(images, 1, h, w), intrinsics, lidar_from_camera, 1)
    expected = slow_sampling(cfg, depth_logits, context, classes, intrinsics, lidar_from_camera, 1)
    assert volumes.shape == (1, cfg.lifted_channels, *cfg.voxel_grid().shape)
    assert volumes.abs().sum() > 0 and (volumes == 0).any()  # some voxels seen, some not
    np.testing.assert_allclose(volumes.double().numpy(), expected, atol=1e-5)
    assert set(outputs) == {"depth_logits", "semantic_logits"}


def test_sample_lifting_trains_end_to_end_and_counts_its_flops():
    cfg = small_config(lifting="sample", semantic="lift", ray_heights=3)
    model = build_model(cfg)
    outputs = model(random_batch(cfg))
    outputs["occupancy_logits"].sum().backward()
    for part in (model.lifting.depth_net.depth, model.lifting.semantic_head):
        assert part.weight.grad is not None and part.weight.grad.abs().sum() > 0
    assert torch.isfinite(outputs["occupancy_logits"]).all()
    flops = model.uncounted_flops()
    assert flops["sample_context"] > 0 and flops["sample_rays"] > 0


@pytest.mark.parametrize("changes", [dict(ray_heights=2), dict(ray_heights=2, lifting="sample"),
                                     dict(ray_heights=-1, lifting="sample", semantic="lift")])
def test_ray_heights_need_the_sample_lifting_with_the_semantic_lift(changes):
    with pytest.raises(ConfigError, match="ray_heights"):
        small_config(**changes)


@pytest.mark.parametrize("changes", [dict(lift_stride=4), dict(voxel_pooling="mean")])
def test_the_splat_options_are_refused_with_the_sample_lifting(changes):
    with pytest.raises(ConfigError, match="apply to splat only"):
        small_config(lifting="sample", **changes)


def test_an_unknown_lifting_fails_naming_the_choices():
    with pytest.raises(ValueError, match="sample, splat"):
        build_model(small_config(lifting="scatter"))
