"""OCFNet's loss on hand-made tensors: class weights, ignore label 255, flow only on GMO voxels,
the depth loss at feature stride, Eq. 4's combination, non-finite inputs."""

import math

import pytest
import torch
import torch.nn.functional as F

from cam4docc.config import ConfigError
from cam4docc.models import LossConfig, OCFNetLoss
from cam4docc.models.losses import LossInputError, downsample_depth

DEPTH_BINS = (1.0, 5.0, 1.0)  # 4 bins: [1, 2), [2, 3), [3, 4), [4, 5) metres


def make_case(frames=2, classes=2):
    """B = 1, T = frames, a 2 x 1 x 1 grid, 1 camera of 2 x 2 pixels at feature stride 2."""
    torch.manual_seed(0)
    outputs = {
        "occupancy_logits": torch.randn(1, frames, classes, 2, 1, 1),
        "flow": torch.randn(1, frames, 3, 2, 1, 1),
        "depth_logits": torch.randn(1, 1, 4, 1, 1),
    }
    batch = {
        "labels": torch.zeros(1, frames, 2, 1, 1, dtype=torch.long),
        "flow": torch.zeros(1, frames, 3, 2, 1, 1),
        "flow_mask": torch.zeros(1, frames, 2, 1, 1, dtype=torch.bool),
        "depth": torch.zeros(1, 1, 2, 2),
    }
    return outputs, batch


def test_occupancy_is_class_weighted_mean_per_frame_and_ignores_255():
    outputs, batch = make_case()
    logits = outputs["occupancy_logits"]
    batch["labels"][0, 0, :, 0, 0] = torch.tensor([0, 1])
    batch["labels"][0, 1, :, 0, 0] = torch.tensor([1, 255])
    loss = OCFNetLoss(LossConfig(class_weights=(1.0, 5.0)), DEPTH_BINS)
    per_frame = loss.occupancy_loss(logits, batch["labels"])
    nll = -F.log_softmax(logits, dim=2)[0, :, :, :, 0, 0]  # T x C x voxel
    frame0 = (1.0 * nll[0, 0, 0] + 5.0 * nll[0, 1, 1]) / 6.0
    frame1 = nll[1, 1, 0]
    torch.testing.assert_close(per_frame, torch.stack([frame0, frame1]))
    # logits at the ignored voxel do not matter, even when they are not finite
    logits2 = logits.clone()
    logits2[0, 1, :, 1] = 1e6
    torch.testing.assert_close(loss.occupancy_loss(logits2, batch["labels"]), per_frame)


def test_a_frame_with_every_voxel_ignored_contributes_zero_not_nan():
    outputs, batch = make_case()
    batch["labels"][:] = 255
    result = OCFNetLoss(LossConfig(), DEPTH_BINS)(outputs, batch)
    assert result["occupancy"] == 0 and all(torch.isfinite(v) for v in result.values())


def test_flow_only_on_gmo_voxels_and_nan_elsewhere_is_never_read():
    outputs, batch = make_case()
    flow = outputs["flow"].clone().requires_grad_(True)
    batch["flow_mask"][0, 0, 1] = True  # one GMO voxel in frame 0, none in frame 1
    batch["flow"][0, 0, :, 1] = torch.tensor([0.5, -2.0, 0.0])[:, None, None]
    batch["flow"][0, 1] = float("nan")  # off the mask: must not leak
    batch["flow"][0, 0, :, 0] = float("inf")
    loss = OCFNetLoss(LossConfig(flow_beta=1.0), DEPTH_BINS)
    per_frame = loss.flow_loss(flow, batch["flow"], batch["flow_mask"])
    difference = flow[0, 0, :, 1, 0, 0] - torch.tensor([0.5, -2.0, 0.0])
    expected0 = F.smooth_l1_loss(difference, torch.zeros(3), beta=1.0)
    torch.testing.assert_close(per_frame, torch.stack([expected0, torch.tensor(0.0)]))
    per_frame.sum().backward()
    assert torch.isfinite(flow.grad).all()
    assert flow.grad[0, 1].abs().sum() == 0 and flow.grad[0, 0, :, 0].abs().sum() == 0
    assert flow.grad[0, 0, :, 1].abs().sum() > 0


def test_non_finite_flow_target_on_the_mask_is_an_error():
    outputs, batch = make_case()
    batch["flow_mask"][0, 0, 0] = True
    batch["flow"][0, 0, 1, 0] = float("nan")
    with pytest.raises(LossInputError, match="flow_mask"):
        OCFNetLoss(LossConfig(), DEPTH_BINS)(outputs, batch)


def test_depth_is_downsampled_by_the_nearest_point_ignoring_zero_and_nan():
    depth = torch.tensor([[[[0.0, 3.7], [float("nan"), 2.2]]]])
    assert downsample_depth(depth, 2).item() == pytest.approx(2.2)
    assert downsample_depth(torch.zeros(1, 1, 2, 2), 2).item() == math.inf


@pytest.mark.parametrize("kind", ["ce", "bce"])
def test_depth_loss_by_hand(kind):
    outputs, batch = make_case()
    batch["depth"][0, 0] = torch.tensor([[0.0, 3.7], [9.0, 2.2]])  # nearest 2.2 m -> bin 1 (9 m is out of range)
    loss = OCFNetLoss(LossConfig(depth_loss=kind), DEPTH_BINS)
    logits = outputs["depth_logits"][0, 0, :, 0, 0]
    log_p = F.log_softmax(logits, 0)
    if kind == "ce":
        expected = -log_p[1]
    else:
        target = torch.tensor([0.0, 1.0, 0.0, 0.0])
        expected = F.binary_cross_entropy(log_p.exp(), target, reduction="sum")
    torch.testing.assert_close(loss.depth_loss(outputs["depth_logits"], batch["depth"]), expected)
    batch["depth"][:] = 0  # no point at all: zero, not NaN
    assert loss.depth_loss(outputs["depth_logits"], batch["depth"]) == 0
    batch["depth"][:] = 99.0  # beyond the last bin
    assert loss.depth_loss(outputs["depth_logits"], batch["depth"]) == 0


def test_total_is_equation_4():
    outputs, batch = make_case(frames=3, classes=3)
    batch["labels"][0, :, 0] = 2
    batch["flow_mask"][0, 2, 0] = True
    batch["flow"][0, 2, :, 0] = 1.5
    batch["depth"][0, 0, 0, 0] = 3.5
    loss = OCFNetLoss(LossConfig(occupancy_weight=0.5, flow_weight=0.05, depth_weight=0.5), DEPTH_BINS)
    result = loss(outputs, batch)
    occupancy = loss.occupancy_loss(outputs["occupancy_logits"], batch["labels"])
    flow = loss.flow_loss(outputs["flow"], batch["flow"], batch["flow_mask"])
    depth = loss.depth_loss(outputs["depth_logits"], batch["depth"])
    torch.testing.assert_close(result["total"], (0.5 * occupancy + 0.05 * flow).mean() + 0.5 * depth)
    torch.testing.assert_close(result["occupancy"], occupancy.mean())
    assert set(result) == {"total", "occupancy", "flow", "depth", "semantic"}
    assert result["semantic"] == 0 and all(v.dim() == 0 for v in result.values())  # no semantic head: 0


def test_present_weight_counts_the_present_cross_entropy_that_many_times():
    """The total with present_weight w is Eq. 4's plus (w - 1) / T x w_occ x CE_0 (T = 3 frames);
    "occupancy" stays the frames' plain mean; with the reference's past frame in front, the weight
    lands on t = 0, not on t = -1."""
    outputs, batch = make_case(frames=3, classes=3)
    batch["labels"][0, 0, 0] = 1
    batch["labels"][0, 1:, 1] = 2
    plain = OCFNetLoss(LossConfig(occupancy_weight=0.5), DEPTH_BINS)
    weighted = OCFNetLoss(LossConfig(occupancy_weight=0.5, present_weight=3.0), DEPTH_BINS)
    occupancy = plain.occupancy_loss(outputs["occupancy_logits"], batch["labels"])
    result = weighted(outputs, batch)
    torch.testing.assert_close(result["total"], plain(outputs, batch)["total"] + 2.0 / 3.0 * 0.5 * occupancy[0])
    torch.testing.assert_close(result["occupancy"], occupancy.mean())
    past_outputs = dict(outputs, occupancy_logits=outputs["occupancy_logits"][:, 1:],
                        occupancy_logits_past=outputs["occupancy_logits"][:, :1],
                        flow=outputs["flow"][:, 1:], flow_past=outputs["flow"][:, :1])
    past_batch = dict(batch, **{key: batch[key][:, 1:] for key in ("labels", "flow", "flow_mask")},
                      **{f"{key}_past": batch[key][:, :1] for key in ("labels", "flow", "flow_mask")})
    with_past = weighted(past_outputs, past_batch)["total"]
    torch.testing.assert_close(with_past, plain(outputs, batch)["total"] + 2.0 / 3.0 * 0.5 * occupancy[1])


@pytest.mark.parametrize("value", [-1.0, float("nan"), float("inf")])
def test_present_weight_must_be_finite_and_not_negative(value):
    with pytest.raises(ConfigError, match="present_weight"):
        LossConfig(present_weight=value)


def test_present_weight_needs_the_per_frame_mean():
    with pytest.raises(ConfigError, match="present_weight.*per_frame"):
        LossConfig(present_weight=2.0, reduction="pooled")
    LossConfig(present_weight=1.0, reduction="pooled")  # Eq. 4's weight is always allowed


def test_non_finite_predictions_give_a_non_finite_total():
    """NaN logits on counted voxels must surface (the engine skips or stops), not be hidden."""
    outputs, batch = make_case()
    outputs["occupancy_logits"][0, 0, :, 0] = float("nan")
    assert not torch.isfinite(OCFNetLoss(LossConfig(), DEPTH_BINS)(outputs, batch)["total"])


def test_bad_targets_fail_loudly():
    outputs, batch = make_case()
    loss = OCFNetLoss(LossConfig(), DEPTH_BINS)
    bad = dict(batch, labels=torch.full_like(batch["labels"], 7))
    with pytest.raises(LossInputError, match="outside 0..1"):
        loss(outputs, bad)
    with pytest.raises(LossInputError, match="labels"):
        loss(outputs, dict(batch, labels=batch["labels"][:, :1]))
    with pytest.raises(LossInputError, match="flow_mask"):
        loss(outputs, {k: v for k, v in batch.items() if k != "flow_mask"})
    with pytest.raises(LossInputError, match="depth_bins"):
        OCFNetLoss(LossConfig(), (2.0, 58.0, 0.5))(outputs, batch)
