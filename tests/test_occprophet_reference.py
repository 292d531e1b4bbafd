"""The ``occprophet`` preset against OccProphet's own code (github JLChen-C/OccProphet), side by side.

Its model code runs from the mirrors named by ``CAM4DOCC_MIRRORS``
(``tests/reference/occprophet_harness.py``, on ``model_harness``'s machinery); without them these
tests skip with the reason. A tiny variant of its task-1 config (the 3.2 m world of
``test_data.make_built_root``, two cameras, 32 x 64 images, 8 depth bins, 8 UNet channels; every
module and option as its config, its ResNet-34 with DCN and context blocks at full width) is
built by its registry; ours is the preset with the same sizes, loaded with its weights through
the key map. Both see one batch of our data loader and must agree: logits and flow to 1e-4
relative, each loss term (its own loss code on its own targets), the gradients and the weights
after one AdamW step (in float64, as ``test_reference_model.one_step`` explains; ``one_step`` says
why float64 is not enough here to reach OCFNet's 1e-5), and the parameter count of the full model.

    CAM4DOCC_MIRRORS=/work/.mirror python -m pytest -q tests/test_occprophet_reference.py
"""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch
from reference import model_harness as base
from reference import occprophet_harness as harness
from test_reference_model import OVERRIDES, TINY, relative, world  # noqa: F401  (the shared batch fixture)

pytestmark = pytest.mark.skipif(harness.missing_mirrors() is not None, reason=str(harness.missing_mirrors()))

TINY_OCCPROPHET = dict(TINY, embed_channels=8, channels_per_head=8)
OCCPROPHET_OVERRIDES = [*OVERRIDES, "model.occprophet.embed_channels=8", "model.occprophet.channels_per_head=8"]


def perturb(model: torch.nn.Module) -> None:
    """Weights its init leaves trivial made non-trivial: norm scales, biases and running statistics,
    the DCN offsets and the context blocks' zero-initialised last conv, the position biases."""
    with torch.no_grad():
        for name, value in model.state_dict().items():
            if not value.is_floating_point():
                continue
            if name.endswith(("conv_offset.weight", "channel_add_conv.3.weight", "relative_position_bias_table")):
                value.copy_(torch.randn_like(value) * 0.02)
            elif name.endswith("running_var") or (name.endswith(".weight") and value.dim() == 1) \
                    or name.endswith("channel_add_conv.1.weight"):
                value.copy_(torch.rand_like(value) * 0.5 + 0.75)
            elif name.endswith(("bias", "running_mean")):
                value.copy_(torch.rand_like(value) * 0.5 - 0.25)


def tiny_pair():
    """(its tiny task-1 model, ours of ``occprophet`` with its weights) on the CPU."""
    from cam4docc.config import resolve_config_path
    from cam4docc.engine.config import load_experiment
    from cam4docc.models import build_model
    from cam4docc.models.occprophet_keys import from_occprophet_state

    torch.manual_seed(0)
    theirs = harness.build_occprophet(harness.tiny_model_config(harness.occprophet_config(), TINY_OCCPROPHET))
    perturb(theirs)
    cfg = load_experiment(resolve_config_path("occprophet"), [*OCCPROPHET_OVERRIDES, "model.pretrained=null"]).model
    ours = build_model(cfg)
    ours.load_state_dict(from_occprophet_state(theirs.state_dict(), ours.state_dict()))
    return theirs, ours


@pytest.fixture(scope="module")
def models():
    return tiny_pair()


def test_the_full_preset_has_its_parameters():
    from cam4docc.config import resolve_config_path
    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.profile import count_model

    theirs = harness.full_model_parameters()
    ours = count_model(dataclasses.replace(load_experiment(resolve_config_path("occprophet")).model))
    assert ours["trainable_parameters"] == theirs["trainable"] == 81_916_634
    print(f"OccProphet {theirs}, ours {ours['parameters']}")


def test_outputs_match_its_code(world, models):  # noqa: F811
    theirs_model, ours = models
    theirs_model.eval()
    ours.eval()
    with torch.no_grad():
        theirs = harness.occprophet_outputs(theirs_model, base.reference_inputs(world, 4))
        mine = ours(world)
    assert theirs["occupancy_logits"].shape[1] == 6  # t = -1..4
    logits = torch.cat([mine["occupancy_logits_past"], mine["occupancy_logits"]], 1)
    flow = torch.cat([mine["flow_past"], mine["flow"]], 1)
    errors = {"logits": relative(logits, theirs["occupancy_logits"]), "flow": relative(flow, theirs["flow"])}
    print("relative differences", errors)
    assert theirs["flow"].abs().max() > 0 and theirs["occupancy_logits"].std() > 0
    assert max(errors.values()) < 1e-4, errors  # measured 1.2e-6 / 1.9e-6
    # its warp writes 4 voxels of each past volume (its loop runs over the index's 4 columns)
    written = (theirs["warped_past"].abs().sum(2) > 0).flatten(2).sum(-1)
    assert written.max() <= 4, written


@pytest.fixture(scope="module")
def one_step(world, models):  # noqa: F811
    """Both models in training mode (float64 copies; geometry float32 as in its float32 run): each
    one's loss terms, gradients and one AdamW step (lr 3e-4, weight decay 0.01). Returns (its loss
    dict, ours weighted alike, the max relative differences of the gradients and of the updated
    weights with their tensors).

    Its warp computes in float32 whatever the model's dtype (ours too, as it): the written past
    voxels and their gradients pass float32's rounding, so in float64 the gradients agree only to
    float32's ~1e-7 of each tensor's largest (measured 1.02e-7), and AdamW's first step,
    lr g / (|g| + 1e-8), turns that into up to 3.1e-5 of a tensor's largest weight where |g| is
    near 1e-8 (measured; OCFNet's warp keeps the dtype and reaches 1e-9 / 1e-5)."""
    from cam4docc.models import build_loss
    from cam4docc.models.occprophet_keys import to_occprophet_state

    theirs, ours = (copy.deepcopy(model) for model in models)
    theirs, ours = base.run_in_double(theirs), ours.double()
    batch = dict(world, images=world["images"].double())
    theirs.train()
    ours.train()
    loss_fn = build_loss(ours.cfg)

    gradients = {}

    def ours_losses():
        terms = loss_fn(ours(batch), batch)
        assert float(terms["depth"]) == 0.0  # its depth loss is disabled
        cfg = ours.cfg.loss
        return {"occupancy": cfg.occupancy_weight * terms["occupancy"], "flow": cfg.flow_weight * terms["flow"]}

    theirs_losses = base.adamw_step(theirs, lambda: harness.occprophet_losses(theirs, base.reference_inputs(batch, 4)),
                                    gradients)
    mine = base.adamw_step(ours, ours_losses, gradients)
    updated = theirs.state_dict()
    differences = {name: relative(value, updated[name])
                   for name, value in to_occprophet_state(ours.state_dict()).items() if value.is_floating_point()}
    worst = max(differences, key=differences.get)
    theirs_gradients = gradients[theirs]
    # gradients that are zero but for rounding (~1e-20: a bias before a softmax or a BatchNorm) have no scale
    gradient_differences = {name: relative(value, theirs_gradients[name])
                            for name, value in to_occprophet_state(gradients[ours]).items()
                            if theirs_gradients[name].abs().max() > 1e-12}
    worst_gradient = max(gradient_differences, key=gradient_differences.get)
    return (theirs_losses, mine, (gradient_differences[worst_gradient], worst_gradient),
            (differences[worst], worst))


def test_each_loss_term_matches_its_code(one_step):
    theirs, mine, _, _ = one_step  # measured 7e-12 / 2e-11
    errors = {"occupancy": abs(mine["occupancy"] - theirs["loss_voxel_ce_c_0"]) / theirs["loss_voxel_ce_c_0"],
              "flow": abs(mine["flow"] - theirs["loss_flow_l1_c_0"]) / theirs["loss_flow_l1_c_0"]}
    print("losses", theirs, "relative differences", errors)
    assert max(errors.values()) < 1e-4, errors


def test_the_gradients_match_its_code(one_step):
    _, _, (difference, worst), _ = one_step
    print("gradients: max relative difference", difference, "in", worst)
    assert difference < 1e-6, (difference, worst)  # measured 1.02e-7 (float32 rounding in its warp)


def test_one_adamw_step_gives_its_weights(one_step):
    _, _, _, (difference, worst) = one_step
    print("weights after one step: max relative difference", difference, "in", worst)
    assert difference < 1e-4, (difference, worst)  # measured 3.1e-5: see one_step


@pytest.mark.parametrize("grid", [(16, 16, 10), (12, 20, 5)])
def test_the_predictor_pads_and_crops_as_its_unet(grid):
    """One stream's Observer -> Forecaster -> Refiner against its ``UNetPredictor`` on grids that are
    not multiples of 2^3 (the full model's 128 x 128 x 10 pads z to 16; mmdet's ``make_divisible``
    takes 12 -> 16, 5 -> 8), in training mode (batch statistics) and eval mode."""
    from cam4docc.models.occprophet_keys import from_occprophet_state
    from cam4docc.models.occprophet_voxel import OccProphetPredictor

    torch.manual_seed(0)
    config = harness.tiny_model_config(harness.occprophet_config(), TINY_OCCPROPHET)["occ_predictor"]
    with harness.occprophet_modules():
        from mmdet3d.models import builder

        theirs = builder.build_neck(copy.deepcopy(config))
    perturb(theirs)
    ours = OccProphetPredictor(8 + 6, 3, 6, 8, 3, 7, 8, 3, 3, False, 1, True)
    prefixed = {f"occupancy_predictor.{k}": v for k, v in ours.state_dict().items()}
    state = from_occprophet_state({f"occ_predictor.{k}": v for k, v in theirs.state_dict().items()}, prefixed)
    ours.load_state_dict({k.removeprefix("occupancy_predictor."): v for k, v in state.items()})
    voxels = torch.randn(1, 3, 14, *grid)
    for mode in (True, False):
        theirs.train(mode)
        ours.train(mode)
        with torch.no_grad(), harness.occprophet_modules():
            expected = theirs(voxels.clone())[1]
        with torch.no_grad():
            got = ours(voxels.clone())
        assert got.shape == expected.shape == (1, 6, 8, *grid)
        print(grid, "train" if mode else "eval", relative(got, expected))
        assert relative(got, expected) < 1e-5, (mode, relative(got, expected))  # measured up to 7.9e-7
