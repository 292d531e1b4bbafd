"""The probes of benchmarks/diagnose_lifting.py on a tiny model: what each replaces, and that
leaving the probe restores OCFNet."""


import pytest
import torch
from test_models import random_batch, small_config

from cam4docc.models import build_model
from cam4docc.models import lifting as lifting_module
from cam4docc.models import ocfnet as ocfnet_module


@pytest.fixture(scope="module")
def diagnose(load_benchmark):
    return load_benchmark("diagnose_lifting")


def batch_with_targets(cfg, seed=0):
    batch = random_batch(cfg, seed=seed)
    grid = cfg.voxel_grid()
    generator = torch.Generator().manual_seed(seed)
    batch["labels"] = torch.randint(0, 2, (1, cfg.num_output_frames, *grid.shape), generator=generator)
    depth = torch.rand(1, len(cfg.cameras), *cfg.image_size, generator=generator) * 8 + 1
    batch["depth"] = depth * (torch.rand(depth.shape, generator=generator) < 0.3)
    return batch


def test_labels_input_replaces_the_present_volume_and_zeroes_the_past(diagnose):
    cfg = small_config()
    model, batch = build_model(cfg), batch_with_targets(cfg)
    with diagnose.probe("labels-input"):
        volumes, _ = model.lift_frames(batch)
    labels = batch["labels"][0, 0]
    assert (volumes[0, :-1] == 0).all()
    assert torch.equal(volumes[0, -1, 0], (labels == 1).float() * 10)
    assert torch.equal(volumes[0, -1, 1], (labels == 0).float())


@pytest.mark.parametrize("label, channel, value", [(1, 0, 10.0), (0, 1, 1.0)])
def test_lidar_input_marks_the_voxel_behind_each_seen_point_by_its_label(diagnose, label, channel, value):
    from cam4docc.models.losses import SEMANTIC_PUSH

    cfg = small_config()
    model, batch = build_model(cfg), batch_with_targets(cfg)
    batch["labels"].fill_(label)
    batch["depth"].zero_()
    depth = 3.0
    batch["depth"][0, 0, 16, 24] = depth  # the front camera's principal point: lidar (d + push, 0, 0.5)
    with diagnose.probe("lidar-input"):
        volumes, _ = model.lift_frames(batch)
    grid = cfg.voxel_grid()
    point = torch.tensor([depth + SEMANTIC_PUSH, 0.0, 0.5])
    index = tuple(((point - torch.tensor(grid.lower)) / grid.voxel_size).floor().long().tolist())
    present = volumes[0, -1]
    assert (volumes[0, :-1] == 0).all()
    assert present[channel][index] == value
    assert torch.count_nonzero(present) == 1


def test_lidar_depth_makes_the_t0_depth_certain_where_a_cell_has_a_point_and_keeps_it_elsewhere(diagnose):
    from cam4docc.models.losses import downsample_depth

    cfg = small_config()
    model, batch = build_model(cfg), batch_with_targets(cfg)
    batch["depth"][..., :8, :16] = 0.0  # two feature cells per camera without a point
    with diagnose.probe("lidar-depth"):
        depth_logits = model(batch)["depth_logits"]  # t = 0: B x N x D x h x w
    low, _, step = cfg.depth_bins
    nearest = downsample_depth(batch["depth"], cfg.feature_stride)
    has_point = torch.isfinite(nearest)
    assert has_point.any() and (~has_point).any()
    expected_bin = torch.floor((nearest - low) / step).long()
    assert torch.equal(depth_logits.argmax(2)[has_point], expected_bin[has_point])
    assert (depth_logits.softmax(2).amax(2)[has_point] > 0.999).all()
    assert (depth_logits.softmax(2).amax(2)[~has_point] < 0.999).all()  # the model's own elsewhere


def test_leaving_a_probe_restores_ocfnet(diagnose):
    saved = ocfnet_module.OCFNet.forward, ocfnet_module.OCFNet.lift_frames, lifting_module.LiftSplat.forward
    for name in diagnose.PROBES:
        with diagnose.probe(name):
            pass
        assert (ocfnet_module.OCFNet.forward, ocfnet_module.OCFNet.lift_frames,
                lifting_module.LiftSplat.forward) == saved
