"""``cam4docc convert-checkpoint --from occprophet``: an mmcv checkpoint of OccProphet -> a cam4docc
checkpoint that ``predict`` loads strictly, forecasting what OccProphet's own model forecasts.

The checkpoints are saved from OccProphet's own tiny model, built by the harness from its mirror
(``tests/reference/occprophet_harness.py``; skipped without ``CAM4DOCC_MIRRORS``); one is saved in
half precision, as its fp16 configs' checkpoints hold their convs."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from reference import model_harness as base
from reference import occprophet_harness as harness
from test_occprophet_reference import OCCPROPHET_OVERRIDES, TINY_OCCPROPHET, perturb
from test_reference_model import world  # noqa: F401  (the shared batch fixture)

from cam4docc.cli import main
from cam4docc.engine.module import load_checkpoint
from cam4docc.models import build_model

pytestmark = pytest.mark.skipif(harness.missing_mirrors() is not None, reason=str(harness.missing_mirrors()))
PRESET = Path(__file__).resolve().parents[1] / "cam4docc" / "configs" / "occprophet" / "occprophet.yaml"


@pytest.fixture(scope="module")
def tiny_preset(tmp_path_factory) -> Path:
    """occprophet at the side-by-side test's tiny sizes, as a YAML with base: the preset."""
    lines = [f"base: {PRESET}", "model:", "  pretrained: null"]
    nested: dict[str, list[str]] = {}
    for override in OCCPROPHET_OVERRIDES:
        key, value = override.removeprefix("model.").split("=", 1)
        if "." in key:
            outer, inner = key.split(".")
            nested.setdefault(outer, []).append(f"    {inner}: {value}")
        else:
            lines.append(f"  {key}: {value}")
    for outer, inner in nested.items():
        lines += [f"  {outer}:", *inner]
    path = tmp_path_factory.mktemp("preset") / "tiny-occprophet.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def theirs():
    torch.manual_seed(0)
    model = harness.build_occprophet(harness.tiny_model_config(harness.occprophet_config(), TINY_OCCPROPHET))
    perturb(model)
    return model.eval()


def mmcv_checkpoint(path: Path, state: dict) -> Path:
    torch.save({"meta": {"epoch": 24, "mmcv_version": "1.4.0", "CLASSES": ["vehicle", "human"]},
                "state_dict": state}, path)
    return path


def test_its_checkpoint_converts_and_forecasts_the_same_occupancy(world, theirs, tiny_preset, tmp_path):  # noqa: F811
    source = mmcv_checkpoint(tmp_path / "OccProphet_4x1_inf-GMO_nuscenes.pth",
                             {f"module.{k}": v for k, v in theirs.state_dict().items()})
    out = tmp_path / "converted.ckpt"
    assert main(["convert-checkpoint", "--from", "occprophet", str(source), "--out", str(out),
                 "--config", str(tiny_preset)]) == 0
    config, state, _ = load_checkpoint(out)  # weights_only=True inside
    assert config.model.name == "occprophet"
    ours = build_model(config.model)
    ours.load_state_dict(state)  # strict
    ours.eval()
    with torch.no_grad():
        expected = harness.occprophet_outputs(theirs, base.reference_inputs(world, 4))["occupancy_logits"][:, 1:]
        forecast = ours(world)["occupancy_logits"]
    assert torch.equal(forecast.argmax(2), expected.argmax(2))  # the same classes in every voxel and frame
    assert (forecast - expected).abs().max() < 1e-4 * expected.abs().max()  # measured 1.2e-6 (side by side)


def test_a_half_precision_checkpoint_converts_to_float32(theirs, tiny_preset, tmp_path):
    half = {k: v.half() if v.is_floating_point() else v for k, v in theirs.state_dict().items()}
    source = mmcv_checkpoint(tmp_path / "fp16.pth", half)
    out = tmp_path / "fp16.ckpt"
    assert main(["convert-checkpoint", "--from", "occprophet", str(source), "--out", str(out),
                 "--config", str(tiny_preset)]) == 0
    _, state, _ = load_checkpoint(out)
    assert all(v.dtype == torch.float32 for v in state.values() if v.is_floating_point())


@pytest.mark.parametrize("damage", ["missing", "unexpected", "not_occprophet"])
def test_a_checkpoint_that_does_not_fit_is_one_line(theirs, tiny_preset, tmp_path, capsys, damage):
    state = dict(theirs.state_dict())
    config = str(tiny_preset)
    if damage == "missing":
        del state["occ_predictor.pred_module.pred_kernel.weight"]
    elif damage == "unexpected":
        state["occ_predictor.extra.weight"] = torch.zeros(1)
    else:
        config = "ocfnet-v1.1"
    source = mmcv_checkpoint(tmp_path / "bad.pth", state)
    out = tmp_path / "bad.ckpt"
    assert main(["convert-checkpoint", "--from", "occprophet", str(source), "--out", str(out),
                 "--config", config]) != 0
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1, error
    named = {"missing": "pred_kernel.weight", "unexpected": "occ_predictor.extra.weight", "not_occprophet": "ocfnet"}
    assert named[damage] in error
    assert not out.exists()
