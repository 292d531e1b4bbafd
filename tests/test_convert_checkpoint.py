"""``cam4docc convert-checkpoint --from reference``: an mmcv checkpoint of the reference's OCFNet ->
a cam4docc checkpoint that ``predict`` loads strictly; missing / unexpected keys in one line.

The first tests make the reference-named checkpoint from our own tiny model (the key map's
inverse); the last saves one from the reference's own model, built by the harness from the
mirrors (skipped without ``CAM4DOCC_MIRRORS``)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from reference import model_harness as harness
from test_reference_model import OVERRIDES, TINY

from cam4docc.cli import main
from cam4docc.engine.module import load_checkpoint
from cam4docc.models import build_model
from cam4docc.models.reference_keys import to_reference_state

PRESET = Path(__file__).resolve().parents[1] / "cam4docc" / "configs" / "ocfnet" / "ocfnet-v1.1.yaml"


@pytest.fixture(scope="module")
def tiny_preset(tmp_path_factory) -> Path:
    """ocfnet-v1.1 at the side-by-side test's tiny sizes, as a YAML with base: the preset."""
    lines = [f"base: {PRESET}", "model:"]
    for override in OVERRIDES:
        key, value = override.removeprefix("model.").split("=", 1)
        if "." in key:  # grid.lower -> nested
            outer, inner = key.split(".")
            lines += [] if f"  {outer}:" in lines else [f"  {outer}:"]
            lines.append(f"    {inner}: {value}")
        else:
            lines.append(f"  {key}: {value}")
    path = tmp_path_factory.mktemp("preset") / "tiny-v1.1.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path


def mmcv_checkpoint(path: Path, state: dict) -> Path:
    torch.save({"meta": {"epoch": 24, "iter": 100, "mmcv_version": "1.4.0", "CLASSES": ["vehicle", "human"]},
                "state_dict": state}, path)
    return path


def ours_as_reference(preset: Path) -> tuple[torch.nn.Module, dict]:
    from cam4docc.engine.config import load_experiment

    torch.manual_seed(3)
    model = build_model(load_experiment(preset).model)
    reference = to_reference_state(model.state_dict())
    reference["img_view_transformer.frustum"] = torch.zeros(3)  # a constant the reference stores: skipped
    return model, reference


def test_a_converted_checkpoint_loads_strictly_with_the_same_weights(tiny_preset, tmp_path):
    model, reference = ours_as_reference(tiny_preset)
    source = mmcv_checkpoint(tmp_path / "epoch_24.pth", {f"module.{k}": v for k, v in reference.items()})
    out = tmp_path / "converted.ckpt"
    assert main(["convert-checkpoint", "--from", "reference", str(source), "--out", str(out),
                 "--config", str(tiny_preset)]) == 0
    config, state, _ = load_checkpoint(out)  # weights_only=True inside
    again = build_model(config.model)
    again.load_state_dict(state)  # strict
    for key, value in model.state_dict().items():
        assert torch.equal(again.state_dict()[key], value), key
    assert config.model.head == "multiscale" and config.model.num_past_outputs == 1


@pytest.mark.parametrize("damage", ["missing", "unexpected"])
def test_a_checkpoint_that_does_not_fit_is_one_line_naming_the_keys(tiny_preset, tmp_path, capsys, damage):
    _, reference = ours_as_reference(tiny_preset)
    if damage == "missing":
        del reference["flow_head.last_conv.bias"]
    else:
        reference["img_neck.extra.weight"] = torch.zeros(1)
    source = mmcv_checkpoint(tmp_path / "bad.pth", reference)
    out = tmp_path / "bad.ckpt"
    assert main(["convert-checkpoint", "--from", "reference", str(source), "--out", str(out),
                 "--config", str(tiny_preset)]) != 0
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1, error
    assert ("flow_head.last_conv.bias" if damage == "missing" else "img_neck.extra.weight") in error
    assert not out.exists()


def test_a_file_that_is_not_a_checkpoint_is_refused(tmp_path, capsys):
    source = tmp_path / "notes.pth"
    source.write_text("not a checkpoint")
    assert main(["convert-checkpoint", "--from", "reference", str(source), "--out", str(tmp_path / "x.ckpt")]) != 0
    assert "notes.pth" in capsys.readouterr().err


@pytest.mark.skipif(harness.missing_mirrors() is not None, reason=str(harness.missing_mirrors()))
def test_a_checkpoint_the_reference_model_saves_converts_and_predicts_the_same(tiny_preset, tmp_path):
    torch.manual_seed(0)
    reference = harness.build_reference_model(harness.tiny_model_config(harness.reference_config(), TINY))
    source = mmcv_checkpoint(tmp_path / "reference.pth", reference.state_dict())
    out = tmp_path / "converted.ckpt"
    assert main(["convert-checkpoint", "--from", "reference", str(source), "--out", str(out),
                 "--config", str(tiny_preset)]) == 0
    config, state, _ = load_checkpoint(out)
    ours = build_model(config.model)
    ours.load_state_dict(state)
    for name, value in reference.state_dict().items():
        if not harness_constant(name):
            assert torch.equal(to_reference_state(ours.state_dict())[name], value), name


def harness_constant(name: str) -> bool:
    from cam4docc.models.reference_keys import REFERENCE_CONSTANTS

    return bool(REFERENCE_CONSTANTS.match(name))
