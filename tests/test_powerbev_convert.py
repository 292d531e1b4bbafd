"""``cam4docc convert-checkpoint --from powerbev``: a Lightning checkpoint saved from PowerBEV's own
model (built from its mirror by ``tests/reference/powerbev_harness.py``) -> a cam4docc checkpoint
that loads strictly and forecasts as PowerBEV does; refusals in one line. Skipped without the
mirrors."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from reference import powerbev_harness as harness
from test_powerbev_reference import THEIRS, make_batch, randomise, relative

from cam4docc.cli import main
from cam4docc.engine.convert_powerbev import load_powerbev_checkpoint
from cam4docc.engine.module import load_checkpoint
from cam4docc.models import build_model
from cam4docc.models.baselines.powerbev_net import ego_egomotion

pytestmark = pytest.mark.skipif(harness.missing_mirrors() is not None, reason=str(harness.missing_mirrors()))

PRESET = Path(__file__).resolve().parents[1] / "cam4docc" / "configs" / "baselines" / "powerbev.yaml"
#: The side-by-side test's tiny sizes as a preset on top of ``powerbev``.
TINY_PRESET = f"""base: {PRESET}
model:
  image_size: [64, 96]
  depth_bins: [2.0, 50.0, 4.0]
  context_channels: 8
  pretrained: null
  powerbev:
    x_bound: [-50.0, 50.0, 2.0]
    y_bound: [-50.0, 50.0, 2.0]
    features: [4, 4, 6, 6, 8]
    latent: 8
"""


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """(their model, its Lightning checkpoint, the tiny preset)."""
    folder = tmp_path_factory.mktemp("powerbev")
    torch.manual_seed(5)
    cfg = harness.powerbev_config(THEIRS)
    theirs = harness.build_powerbev(cfg)
    randomise(theirs, 6)
    checkpoint = folder / "PowerBEV_tiny.ckpt"
    harness.save_lightning_checkpoint(theirs, checkpoint, cfg)
    preset = folder / "powerbev-tiny.yaml"
    preset.write_text(TINY_PRESET)
    return theirs.eval(), checkpoint, preset


def test_a_powerbev_checkpoint_converts_and_forecasts_the_same(saved, tmp_path, capsys):
    theirs, checkpoint, preset = saved
    out = tmp_path / "powerbev.ckpt"
    assert main(["convert-checkpoint", "--from", "powerbev", str(checkpoint), "--out", str(out),
                 "--config", str(preset)]) == 0
    assert "tensors of PowerBEV" in capsys.readouterr().out
    config, state, _ = load_checkpoint(out)
    assert config.model.powerbev.centres_from_past  # its weights trained frame t = -1: its centres there
    model = build_model(config.model)
    model.load_state_dict(state)  # strict
    model.eval()
    batch = make_batch(7)
    with torch.no_grad():
        ours = model(batch)
        ego = model.ego_from_lidar
        ref = theirs(batch["images"], batch["intrinsics"], ego @ batch["lidar_from_camera"],
                     ego_egomotion(batch["present_from_lidar"], ego))
    # measured 3e-7 / 7e-7 as in test_powerbev_reference (the same weights after the round trip)
    assert relative(ours["bev_segmentation"], ref["segmentation"]) < 1e-4
    assert relative(ours["bev_flow"], ref["instance_flow"]) < 1e-4
    assert float(ours["uncertainty"][0]) == pytest.approx(float(theirs.segmentation_weight.detach()))


class Payload:  # any other object in the pickle is refused, never constructed
    pass


def test_refusals_name_the_problem(saved, tmp_path, capsys):
    theirs, checkpoint, preset = saved
    payload = load_powerbev_checkpoint(checkpoint)
    payload["callbacks"] = Payload()
    torch.save(payload, tmp_path / "object.ckpt")
    args = ["--out", str(tmp_path / "out.ckpt"), "--config", str(preset)]
    assert main(["convert-checkpoint", "--from", "powerbev", str(tmp_path / "object.ckpt"), *args]) != 0
    assert "refused" in capsys.readouterr().err
    # the long preset's grid (200 x 200 at 0.5 m, 224 x 480 images) is not this checkpoint's
    assert main(["convert-checkpoint", "--from", "powerbev", str(checkpoint), "--out", str(tmp_path / "o.ckpt")]) != 0
    assert "bev_resolution" in capsys.readouterr().err
    assert not (tmp_path / "out.ckpt").exists() and not (tmp_path / "o.ckpt").exists()
