"""``model.ground_plane_z``: the depth net's inverse-ground-depth channel."""

import torch
from test_models import random_batch, small_config

from cam4docc.models import build_model
from cam4docc.models.lifting import inverse_ground_depth


def test_inverse_ground_depth_is_where_each_cell_ray_meets_the_plane():
    cfg = small_config()
    batch = random_batch(cfg)  # front camera 0.5 m above the LiDAR, looking along +x, fy = 20, cy = 16
    ground = inverse_ground_depth(batch["intrinsics"][0, -1], batch["lidar_from_camera"][0, -1], (4, 6), 8, -1.5)
    assert ground.shape == (2, 1, 4, 6)
    rows = torch.arange(4) * 8 + 3.5  # the cells' centre rows
    descent = ((rows - 16) / 20).clamp_min(0)  # metres down per metre of depth
    expected = 10.0 * descent / 2.0  # 2 m above the plane: depth = 2 / descent
    assert torch.allclose(ground[0, 0], expected[:, None].expand(4, 6))
    assert (ground[0, 0, :2] == 0).all()  # above the horizon: the ray never meets the ground


def test_the_ground_channel_reaches_the_depth_net_and_changes_its_output():
    cfg = small_config(ground_plane_z=-1.5)
    model, batch = build_model(cfg), random_batch(cfg)
    assert model.lifting.depth_net.reduce[0].in_channels == model.image_encoder.out_channels + 1
    with torch.no_grad():
        before = model(batch)["depth_logits"]
        model.lifting.ground_z = -2.5  # the same cameras 1 m higher above the ground: only the channel changes
        after = model(batch)["depth_logits"]
    assert not torch.allclose(before, after)
    assert small_config().ground_plane_z is None  # off by default (the paper)
