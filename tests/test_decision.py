"""The forecast's decision rule (cam4docc.models.decision, ``model.logit_adjustment``): the fast
per-class shift against a slow per-voxel rule written from its definition, its limits, and what
``predict --ckpt`` accepts."""

from __future__ import annotations

import math

import pytest
import torch

from cam4docc.cli import main as cli_main
from cam4docc.config import ConfigError
from cam4docc.models import ModelConfig, decision_logits
from cam4docc.models.config import LossConfig


def _config(tau: float, weights=(1.0, 5.0, 1.0), classes: int = 3, name: str = "ocfnet") -> ModelConfig:
    return ModelConfig(name=name, image_size=(32, 64), num_classes=classes, logit_adjustment=tau,
                       loss=LossConfig(class_weights=weights))


def slow_decision(logits: torch.Tensor, weights, tau: float) -> torch.Tensor:
    """Per voxel: the class maximising softmax(logits)_c / w_c ** tau (the unweighted posterior's
    argmax at tau = 1), from the definition, one voxel at a time."""
    classes = logits.shape[0]
    flat = logits.reshape(classes, -1)
    out = torch.empty(flat.shape[1], dtype=torch.long)
    for v in range(flat.shape[1]):
        p = torch.softmax(flat[:, v].double(), 0)
        out[v] = max(range(classes), key=lambda c: float(p[c]) / weights[c] ** tau)
    return out.view(logits.shape[1:])


@pytest.mark.parametrize("tau", [0.0, 0.5, 1.0, 2.0])
def test_decision_matches_the_slow_rule(tau):
    torch.manual_seed(0)
    weights = (1.0, 5.0, 2.0)
    logits = torch.randn(2, 3, 4, 5, 3) * 2  # T x C x X x Y x Z
    fast = decision_logits(logits, _config(tau, weights)).argmax(1)
    for t in range(2):
        assert torch.equal(fast[t], slow_decision(logits[t], weights, tau))


def test_zero_is_the_paper_argmax_and_a_larger_tau_calls_fewer_gmo_voxels():
    logits = torch.randn(1, 5, 2, 6, 6, 2)  # B x T x C x X x Y x Z
    assert decision_logits(logits, _config(0.0, classes=2)) is logits
    counts = [int((decision_logits(logits, _config(tau, classes=2)).argmax(2) == 1).sum()) for tau in (0, 0.5, 1, 2)]
    assert counts == sorted(counts, reverse=True) and counts[0] > counts[-1]
    # two classes, weights 1 / 5: GMO exactly where its softmax exceeds 5^tau / (1 + 5^tau)
    p = torch.softmax(logits, 2)[:, :, 1]
    for tau in (0.5, 1.0):
        expected = p > 5 ** tau / (1 + 5 ** tau)
        assert torch.equal(decision_logits(logits, _config(tau, classes=2)).argmax(2) == 1, expected)


@pytest.mark.parametrize("tau, weights, name, problem", [
    (-0.5, (1.0, 5.0, 1.0), "ocfnet", ">= 0"),
    (math.nan, (1.0, 5.0, 1.0), "ocfnet", "finite"),
    (math.inf, (1.0, 5.0, 1.0), "ocfnet", "finite"),
    (1.0, (0.0, 5.0, 1.0), "ocfnet", "positive loss.class_weights"),
    (1.0, (1.0, 5.0, 1.0), "powerbev", "PowerBEV-3D"),
])
def test_bad_adjustments_fail_naming_the_key(tau, weights, name, problem):
    with pytest.raises(ConfigError, match=f"model.logit_adjustment.*{problem}"):
        _config(tau, weights, name=name)


def test_predict_takes_no_other_model_override(tmp_path, capsys):
    code = cli_main(["predict", "--ckpt", str(tmp_path / "x.ckpt"), "--data", str(tmp_path), "--out",
                     str(tmp_path / "p"), "model.num_future=2"])
    assert code != 0
    assert "model.num_future=2" in capsys.readouterr().err
    code = cli_main(["predict", "--ckpt", str(tmp_path / "x.ckpt"), "--data", str(tmp_path), "--out",
                     str(tmp_path / "p"), "model.logit_adjustment=half"])
    assert code != 0
    assert "not a number" in capsys.readouterr().err


def test_validation_iou_scores_the_decision_rule():
    """What training validates (engine.module's val IoU) is the forecast at the config's rule: a
    GMO logit 1.0 above free is GMO at the argmax and free once 1 x log 5 is taken off it."""
    from torch import nn

    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.module import OCFNetModule

    frames, shape = 3, (4, 4, 2)

    class Constant(nn.Module):
        def forward(self, batch):
            logits = torch.zeros(1, frames, 2, *shape)
            logits[:, :, 1] = 1.0
            return {"occupancy_logits": logits}

    labels = torch.zeros(1, frames, *shape, dtype=torch.long)
    labels[:, :, :2] = 1  # half the voxels GMO
    batch = {"sequence_id": ["s"], "labels": labels}
    scores = {}
    for tau in (0.0, 1.0):
        config = load_experiment("tiny", ["model.num_future=2", f"model.logit_adjustment={tau}"])
        module = OCFNetModule(config, Constant(), lambda outputs, batch: {"total": torch.zeros(())})
        module.log = lambda *args, **kwargs: None  # no trainer here to log to
        module.validation_step(batch, 0)
        scores[tau] = module.val_iou.compute()["IoU_c"]["GMO"]
    assert scores == {0.0: pytest.approx(50.0), 1.0: 0.0}
