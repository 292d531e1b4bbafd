"""The ``ocfnet-v1.1`` and ``ocfnet-v1.2`` presets against the reference's own OCFNet, side by side.

The reference's model code runs from the mirrors named by ``CAM4DOCC_MIRRORS``
(``tests/reference/model_harness.py``); without them these tests skip with the reason. A tiny
variant of its V1.1 config (a 3.2 m world, two cameras, 32 x 64 images, 8 depth bins, few channels;
every module as V1.1) is built by its registry; ours is the preset with the same sizes, loaded with
the reference's weights through the key map. Both see one batch of our data loader (a hand-made
built root, ``tests/test_data.py``) and must agree: logits and flow to 1e-4 relative, each loss term
(the reference's own loss code on its own targets), and the weights after one AdamW step to 1e-5
(in float64: ``one_step`` says why). V1.2 (nine classes) the same, on that batch with its GMO
voxels given the eight categories.

    CAM4DOCC_MIRRORS=/work/.mirror python -m pytest -q tests/test_reference_model.py
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from reference import model_harness as harness

pytestmark = pytest.mark.skipif(harness.missing_mirrors() is not None, reason=str(harness.missing_mirrors()))

PAPER_PARAMETERS = 370e6
#: The tiny world of ``test_data.make_built_root``: 16 x 16 x 8 voxels of 0.2 m, the model's too.
TINY = dict(harness.TINY, image_size=(32, 64), point_cloud_range=(-1.6, -1.6, -0.8, 1.6, 1.6, 0.8),
            voxel_step=0.2, depth_bins=(0.5, 4.5, 0.5))
OVERRIDES = [
    "model.image_size=[32,64]", "model.cameras=[CAM_FRONT,CAM_BACK]", "model.fpn_channels=16",
    "model.depth_net_channels=64", "model.context_channels=8", "model.voxel_factor=1",
    "model.depth_bins=[0.5,4.5,0.5]", "model.voxel_channels_per_frame=[4,8,16,32]",
    "model.decoder_channels_per_frame=8", "model.pretrained=null",
    "model.grid.lower=[-1.6,-1.6,-0.8]", "model.grid.upper=[1.6,1.6,0.8]",
]


def relative(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b|."""
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-12))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """One batch of our data loader on the hand-made built root, with t = -1 targets added (the
    reference supervises its six frames t = -1..4; our builder stores t = 0..Nf)."""
    from test_data import make_built_root

    from cam4docc.data import DataConfig, InputSpec, OccupancyDataset, collate

    root = tmp_path_factory.mktemp("built")
    ids = make_built_root(root, num_sequences=1, num_past=2, num_future=4)
    spec = InputSpec(image_size=(32, 64), cameras=("CAM_FRONT", "CAM_BACK"), num_past=2, num_future=4,
                     voxel_factor=1)
    dataset = OccupancyDataset(root, "train", 1, spec, DataConfig(augment=False, workers=0), train=False)
    batch = collate([dataset[0]])
    assert batch["sequence_id"] == ids[:1]
    generator = torch.Generator().manual_seed(0)
    batch["labels_past"] = batch["labels"][:, :1].clone()
    batch["flow_mask_past"] = batch["labels_past"] == 1
    batch["flow_past"] = torch.randn(batch["flow"][:, :1].shape, generator=generator)
    return batch


@pytest.fixture(scope="module")
def models():
    """(the reference's tiny V1.1 model, ours with its weights) on the CPU."""

    return tiny_pair("ocfnet-v1.1", harness.CONFIG_V11)


def tiny_pair(preset: str, reference_config_path: str):
    """The reference's tiny model of ``reference_config_path`` (non-trivial norm weights, biases
    and running statistics; a non-zero DCN offset) and ours of ``preset`` with its weights."""
    from cam4docc.config import resolve_config_path
    from cam4docc.engine.config import load_experiment
    from cam4docc.models import build_model
    from cam4docc.models.reference_keys import from_reference_state

    torch.manual_seed(0)
    config = harness.reference_config(path=reference_config_path)
    reference = harness.build_reference_model(harness.tiny_model_config(config, TINY))
    with torch.no_grad():
        for name, value in reference.state_dict().items():
            if not value.is_floating_point() or not (name.endswith(("running_var", "bias", "conv_offset.weight"))
                                                     or ".bn" in name):
                continue
            if name.endswith("conv_offset.weight"):
                value.copy_(torch.randn_like(value) * 0.02)
            elif name.endswith(("running_var", "weight")):
                value.copy_(torch.rand_like(value) * 0.5 + 0.75)
            else:
                value.copy_(torch.rand_like(value) * 0.5 - 0.25)
    cfg = load_experiment(resolve_config_path(preset), OVERRIDES).model
    ours = build_model(cfg)
    ours.load_state_dict(from_reference_state(reference.state_dict(), ours.state_dict()))
    return reference, ours


def test_the_full_preset_has_the_reference_models_parameters():
    from cam4docc.engine.profile import count_model
    from cam4docc.models import load_model_config

    reference = harness.full_model_parameters()
    ours = count_model(dataclasses.replace(load_model_config("cam4docc/configs/ocfnet/ocfnet-v1.1.yaml")))
    assert ours["trainable_parameters"] == reference["trainable"] == 384_117_835
    print(f"reference {reference}, ours {ours['parameters']}, paper x{reference['trainable'] / PAPER_PARAMETERS:.3f}")


def test_the_v12_preset_has_the_reference_v12_models_parameters_and_nine_classes():
    from cam4docc.config import resolve_config_path
    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.profile import count_model

    cfg = load_experiment(resolve_config_path("ocfnet-v1.2")).model
    assert cfg.num_classes == 9  # free + the eight GMO categories (use_separate_classes)
    reference = harness.full_model_parameters(harness.CONFIG_V12)
    assert count_model(cfg)["trainable_parameters"] == reference["trainable"]


@pytest.mark.parametrize("version", ["v1.1", "v1.2"])
def test_outputs_match_the_reference(world, models, version):
    reference, ours = models if version == "v1.1" else tiny_pair("ocfnet-v1.2", harness.CONFIG_V12)
    reference.eval()
    ours.eval()
    with torch.no_grad():
        theirs = harness.reference_outputs(reference, harness.reference_inputs(world, 4))
        mine = ours(world)
    assert theirs["occupancy_logits"].shape[1] == 6  # t = -1..4
    assert theirs["occupancy_logits"].shape[2] == {"v1.1": 2, "v1.2": 9}[version]
    logits = torch.cat([mine["occupancy_logits_past"], mine["occupancy_logits"]], 1)
    flow = torch.cat([mine["flow_past"], mine["flow"]], 1)
    errors = {"logits": relative(logits, theirs["occupancy_logits"]), "flow": relative(flow, theirs["flow"])}
    print("relative differences", errors)
    assert theirs["flow"].abs().max() > 0 and theirs["occupancy_logits"].std() > 0
    assert max(errors.values()) < 1e-4, errors


def eight_class_world(world: dict) -> dict:
    """``world`` with its GMO voxels (label 1) given the eight categories 1..8 by position (each
    frame's GMO voxels in flat order cycle through them), for V1.2's nine classes."""
    out = dict(world)
    for key in ("labels", "labels_past"):
        labels = world[key].clone()
        gmo = labels == 1
        labels[gmo] = (torch.arange(int(gmo.sum())) % 8 + 1).to(labels.dtype)
        out[key] = labels
    assert set(out["labels"].unique().tolist()) >= set(range(1, 9))
    return out


@pytest.fixture(scope="module", params=["v1.1", "v1.2"])
def one_step(request, world, models):
    """Both models in training mode, the same dropout masks: each one's loss terms and one AdamW
    step (lr 3e-4, weight decay 0.01), for V1.1 and for V1.2 (nine classes, ``eight_class_world``).
    Returns (the reference's loss dict, ours weighted alike, max relative difference of the
    updated weights and its tensor).

    Run in float64 (copies of both models; the images in float64, the geometry float32 as in the
    float32 run: ``harness.run_in_double``): AdamW's first step is lr x g / (|g| + eps), about
    lr x sign(g), so a gradient near zero whose sign float32's rounding flips (|g| ~ 1e-7 beside
    a tensor maximum of 40) moves its weight by 2 lr, 0.04 of the tensor's largest weight, in two
    float32 runs whose gradients agree to 1e-6. In float64 they agree to ~1e-9."""
    import copy

    from cam4docc.models import build_loss
    from cam4docc.models.reference_keys import to_reference_state

    if request.param == "v1.1":
        reference, ours = (copy.deepcopy(model) for model in models)
    else:
        reference, ours = tiny_pair("ocfnet-v1.2", harness.CONFIG_V12)
        world = eight_class_world(world)
    reference, ours = harness.run_in_double(reference), ours.double()
    world = dict(world, images=world["images"].double())
    reference.train()
    ours.train()
    loss_fn = build_loss(ours.cfg)

    def ours_losses():
        terms = loss_fn(ours(world), world)
        assert float(terms["depth"]) == 0.0  # the reference's depth loss is disabled
        cfg = ours.cfg.loss
        return {"occupancy": cfg.occupancy_weight * terms["occupancy"], "flow": cfg.flow_weight * terms["flow"]}

    inputs = harness.reference_inputs(world, 4)
    theirs = harness.adamw_step(reference, lambda: harness.reference_losses(reference, inputs))
    mine = harness.adamw_step(ours, ours_losses)
    updated = reference.state_dict()
    differences = {name: relative(value, updated[name]) for name, value in to_reference_state(ours.state_dict()).items()
                   if value.is_floating_point()}
    worst = max(differences, key=differences.get)
    return theirs, mine, differences[worst], worst


def test_each_loss_term_matches_the_reference(one_step):
    theirs, mine, _, _ = one_step
    errors = {"occupancy": abs(mine["occupancy"] - theirs["loss_voxel_ce_c_0"]) / theirs["loss_voxel_ce_c_0"],
              "flow": abs(mine["flow"] - theirs["loss_flow_l1_c_0"]) / theirs["loss_flow_l1_c_0"]}
    print("losses", theirs, "relative differences", errors)
    assert max(errors.values()) < 1e-4, errors


def test_one_adamw_step_gives_the_reference_weights(one_step):
    _, _, difference, worst = one_step
    print("weights after one step: max relative difference", difference, "in", worst)
    assert difference < 1e-5, (difference, worst)


@pytest.mark.parametrize("chunk_gradient", [True, False])
def test_the_nearest_warp_and_its_gradient_are_the_references(chunk_gradient):
    """``nearest_warp`` against the reference's own ``OCFNet.warp_features`` on one sample (a 16 x 16
    x 8 volume, a rotation and a translation): the same forward; the same gradient with
    ``chunk_gradient`` (its N x 1 batch index broadcasts each chunk's write n x n, so its backward
    gives each written voxel n times its gradient), 1 / n of it without."""
    import math
    import types

    from cam4docc import geometry
    from cam4docc.models.reference_voxel import grid_scale_and_shift, nearest_warp, to_voxel_units

    grid = geometry.VoxelGrid(lower=TINY["point_cloud_range"][:3], upper=TINY["point_cloud_range"][3:],
                              voxel_size=TINY["voxel_step"])
    scale, shift = grid_scale_and_shift(grid)
    extent = [high - low for low, high in zip(grid.lower, grid.upper)]
    fake = types.SimpleNamespace(spatial_extent3d=extent, **{f"ego_center_shift_proportion_{axis}": s / n for axis, s, n
                                                             in zip("xyz", shift, grid.shape)})
    angle = 0.3
    transform = torch.eye(4)[None].clone()
    transform[0, :2, :2] = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    transform[0, :3, 3] = torch.tensor([0.5, -0.3, 0.1])
    volume = torch.randn(1, 3, *grid.shape, generator=torch.Generator().manual_seed(0))
    weights = torch.randn(volume.shape, generator=torch.Generator().manual_seed(1))
    theirs_in, ours_in = volume.clone().requires_grad_(), volume.clone().requires_grad_()
    theirs = harness.load_reference().OCFNet.warp_features(fake, theirs_in, transform.clone(), 0)
    ours = nearest_warp(ours_in, to_voxel_units(transform, scale), shift, chunk_gradient=chunk_gradient)
    assert torch.equal(ours, theirs) and ours.abs().sum() > 0
    (theirs * weights).sum().backward()
    (ours * weights).sum().backward()
    if chunk_gradient:
        assert torch.allclose(ours_in.grad, theirs_in.grad, rtol=1e-6, atol=0)
    else:  # theirs: n x ours wherever a gradient arrives, n = the kept voxels // 32 (each chunk's size)
        written = ours_in.grad != 0
        assert torch.equal(written, theirs_in.grad != 0) and written.any()
        ratio = theirs_in.grad[written] / ours_in.grad[written]
        assert ratio.min() > 1 and torch.allclose(ratio, ratio.round()) and ratio.round().unique().numel() == 1
