"""PowerBEV's network and losses (``name: powerbev``) against PowerBEV's own code run from a mirror
of github EdwardLeeLPZ/PowerBEV (``tests/reference/powerbev_harness.py``): the same weights
(PowerBEV's state dict converted by our key map), the same inputs -> the same BEV segmentation
and flow logits and the same losses. Skipped with the reason when the mirrors are missing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from reference import powerbev_harness as harness

from cam4docc import geometry as geo
from cam4docc.models.baselines.powerbev_keys import PowerBEVKeyError, from_powerbev_state
from cam4docc.models.baselines.powerbev_losses import powerbev_loss_terms
from cam4docc.models.baselines.powerbev_net import PowerBEVNet, ego_egomotion
from cam4docc.models.config import ModelConfig, PowerBEVConfig
from cam4docc.synthetic import sensors

pytestmark = pytest.mark.skipif(harness.missing_mirrors() is not None, reason=str(harness.missing_mirrors()))

#: The tiny pair: PowerBEV's config (its names) and ours, the same network at CPU size.
THEIRS = {"IMAGE": {"FINAL_DIM": (64, 96)},
          "LIFT": {"X_BOUND": [-50.0, 50.0, 2.0], "Y_BOUND": [-50.0, 50.0, 2.0], "D_BOUND": [2.0, 50.0, 4.0]},
          "MODEL": {"ENCODER": {"OUT_CHANNELS": 8}, "STCONV": {"NUM_FEATURES": [4, 4, 6, 6, 8], "LATENT_DIM": 8},
                    "BN_MOMENTUM": 0.05}}
OURS = ModelConfig(name="powerbev", image_size=(64, 96), feature_stride=8, depth_bins=(2.0, 50.0, 4.0),
                   context_channels=8, powerbev=PowerBEVConfig(
                       x_bound=(-50.0, 50.0, 2.0), y_bound=(-50.0, 50.0, 2.0), features=(4, 4, 6, 6, 8), latent=8))


def randomise(model: torch.nn.Module, seed: int) -> None:
    """BatchNorm affine and running statistics away from their defaults (so that a wrongly mapped
    BN shows), the rest at torch's default init; the uncertainty weights non-zero."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.weight.copy_(1 + 0.1 * torch.randn(module.weight.shape, generator=g))
                module.bias.copy_(0.1 * torch.randn(module.bias.shape, generator=g))
                module.running_mean.copy_(0.1 * torch.randn(module.running_mean.shape, generator=g))
                module.running_var.copy_(0.5 + torch.rand(module.running_var.shape, generator=g))
        model.segmentation_weight.fill_(0.3)
        model.flow_weight.fill_(-0.2)


def make_batch(seed: int, frames: int = 3, size: tuple[int, int] = (64, 96)) -> dict:
    """Our batch contract for the synthetic rig (LiDAR frame) with an ego vehicle moving and turning."""
    g = torch.Generator().manual_seed(seed)
    ego_from_lidar = sensors.ego_from_lidar()
    lidar_from_camera = np.stack([np.linalg.inv(ego_from_lidar) @ c.ego_from_camera() for c in sensors.CAMERAS])
    intrinsics = np.stack([c.intrinsic(size) for c in sensors.CAMERAS])
    poses = np.stack([geo.make_transform(geo.yaw_to_matrix(0.05 * d), (-2.0 * d, 0.7 * d, 0.02 * d))
                      for d in range(frames - 1, -1, -1)])
    return {"images": torch.randn(1, frames, 6, 3, *size, generator=g),
            "intrinsics": torch.from_numpy(intrinsics).float().expand(1, frames, 6, 3, 3).clone(),
            "lidar_from_camera": torch.from_numpy(lidar_from_camera).float().expand(1, frames, 6, 4, 4).clone(),
            "present_from_lidar": torch.from_numpy(poses).float()[None]}


@pytest.fixture(scope="module")
def pair():
    torch.manual_seed(0)
    theirs = harness.build_powerbev(harness.powerbev_config(THEIRS))
    randomise(theirs, 1)
    ours = PowerBEVNet(OURS)
    ours.load_state_dict(from_powerbev_state(theirs.state_dict(), ours.state_dict(), "efficientnet_b4", {}, "theirs"))
    return theirs.eval(), ours.eval()


def relative(ours: torch.Tensor, theirs: torch.Tensor) -> float:
    return float((ours - theirs).abs().max() / theirs.abs().max())


def test_forward_equal(pair):
    theirs, ours = pair
    batch = make_batch(2)
    with torch.no_grad():
        out = ours(batch)
        ego = ours.ego_from_lidar
        ref = theirs(batch["images"], batch["intrinsics"], ego @ batch["lidar_from_camera"],
                     ego_egomotion(batch["present_from_lidar"], ego))
    assert out["bev_segmentation"].shape == ref["segmentation"].shape == (1, 6, 2, 50, 50)
    assert out["bev_flow"].shape == ref["instance_flow"].shape == (1, 6, 2, 50, 50)
    # measured 2.9e-7 (segmentation) and 8.8e-7 (flow) of the largest logit: float32 rounding
    # (PowerBEV sums BEV cells by a cumulative sum, we by index_add); x100 margin to the 1e-4
    assert relative(out["bev_segmentation"], ref["segmentation"]) < 1e-4
    assert relative(out["bev_flow"], ref["instance_flow"]) < 1e-4


def test_training_mode_and_losses_equal(pair):
    """Training-mode forward (batch statistics; drop-connect off in both: it is random) and PowerBEV's
    ``calculate_loss`` on the same targets, with its uncertainty weights."""
    theirs, ours = pair
    theirs_cfg = harness.powerbev_config(THEIRS)
    batch = make_batch(3)
    g = torch.Generator().manual_seed(4)
    segmentation = (torch.rand(1, 6, 1, 50, 50, generator=g) < 0.1).long()
    segmentation[:, 0] = 255  # t = -1 unlabelled, as in our batches
    segmentation[..., :3, :] = 255
    flow = torch.randn(1, 6, 2, 50, 50, generator=g) * 3
    flow = torch.where(segmentation.expand_as(flow) == 1, flow, torch.full_like(flow, 255.0))
    for module in (theirs, ours):
        module.train()
        for m in module.modules():
            if type(m).__name__ in ("MBConvBlock", "MBConv"):
                m.eval()  # drop-connect is random: off in both (their blocks read self.training)
    try:
        with torch.no_grad(), harness.float64_cell_sums():
            ego = ours.ego_from_lidar
            out = ours(batch)
            ref = theirs(batch["images"], batch["intrinsics"], ego @ batch["lidar_from_camera"],
                         ego_egomotion(batch["present_from_lidar"], ego))
            ours_losses = powerbev_loss_terms(out, segmentation, flow, OURS)
            labels = {"segmentation": segmentation, "flow": flow}
            theirs_losses = harness.powerbev_losses(theirs, theirs_cfg, ref, labels)
    finally:
        theirs.eval(), ours.eval()
    # measured 3.5e-6 / 5.8e-6 of the largest logit with PowerBEV's cell sums in float64 (5.6e-5 /
    # 5.3e-5 with its float32 running sum, which batch statistics amplify): x17 margin
    assert relative(out["bev_segmentation"], ref["segmentation"]) < 1e-4
    assert relative(out["bev_flow"], ref["instance_flow"]) < 1e-4
    for key, value in theirs_losses.items():
        # measured up to 1.4e-7 relative (the flow term)
        assert abs(float(ours_losses[key]) - float(value)) <= 1e-5 * max(abs(float(value)), 1e-6), key
    assert abs(float(ours_losses["total"]) - float(sum(theirs_losses.values()))) <= 1e-5 * float(ours_losses["total"])


def test_full_size_parameters_equal():
    """The long setting (powerbev.yml): our preset's parameters are PowerBEV's, tensor for tensor."""
    from cam4docc.config import resolve_config_path
    from cam4docc.engine.config import load_experiment

    long = harness.powerbev_config({"MODEL": {"BN_MOMENTUM": 0.05}})
    theirs = harness.build_powerbev(long)
    cfg = dataclasses.replace(load_experiment(resolve_config_path("powerbev")).model, pretrained=None)
    with torch.device("meta"):
        ours = PowerBEVNet(cfg)
    state = from_powerbev_state(theirs.state_dict(), ours.state_dict(), "efficientnet_b4", {}, "theirs")
    assert set(state) == set(ours.state_dict())
    count = sum(p.numel() for p in theirs.parameters() if p.requires_grad)
    assert count == sum(p.numel() for p in ours.parameters()) == 38_893_350  # measured


def test_key_map_is_strict(pair):
    theirs, ours = pair
    state = dict(theirs.state_dict())
    state.pop("stconv.flow_head.last_conv.bias")
    with pytest.raises(PowerBEVKeyError, match="missing flow_head.out.bias"):
        from_powerbev_state(state, ours.state_dict(), "efficientnet_b4", {}, "theirs")
    state = dict(theirs.state_dict(), **{"stconv.extra.weight": torch.zeros(1)})
    with pytest.raises(PowerBEVKeyError, match="unknown PowerBEV tensor"):
        from_powerbev_state(state, ours.state_dict(), "efficientnet_b4", {}, "theirs")
    grid = {"bev_resolution": torch.tensor([0.5, 0.5, 20.0])}
    with pytest.raises(PowerBEVKeyError, match="bev_resolution"):
        from_powerbev_state(theirs.state_dict(), ours.state_dict(), "efficientnet_b4", grid, "theirs")
