"""Training memory known before a GPU is rented (cam4docc.engine.memory): the fake-tensor estimate
of a training step against a real CPU step of the same model, activation checkpointing
(model.checkpointing) against none, and ``cam4docc profile --memory``."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from cam4docc.cli import main
from cam4docc.engine.memory import GiB, estimate_training_memory, fits, measure_training_memory
from cam4docc.engine.profile import synthetic_batch
from cam4docc.models import build_loss, build_model, load_model_config

# the tiny preset at 32 x 64 images: every part of OCFNet, a step of a few seconds
SMALL = {"image_size": (32, 64), "pretrained_path": None}


def small_config(**overrides):
    return dataclasses.replace(load_model_config("tiny"), **SMALL, **overrides)


@pytest.fixture(scope="module")
def estimate():
    return estimate_training_memory(small_config())


def test_checkpointing_gives_the_same_loss_gradients_and_parameter_names():
    results = {}
    for checkpointing in (False, True):
        cfg = small_config(checkpointing=checkpointing)
        torch.manual_seed(0)
        model = build_model(cfg).train()
        batch = synthetic_batch(cfg, 1)
        total = build_loss(cfg)(model(batch), batch)["total"]
        total.backward()
        grads = {name.replace("_checkpoint_wrapped_module.", ""): p.grad for name, p in model.named_parameters()}
        results[checkpointing] = (float(total.detach()), grads, list(model.state_dict()))
    (loss, grads, names), (loss_cp, grads_cp, names_cp) = results[False], results[True]
    assert names == names_cp and list(grads) == list(grads_cp)  # checkpoints load either way
    # the recomputed forward repeats the same CPU operations: measured identical (max difference 0.0)
    assert loss_cp == pytest.approx(loss, rel=1e-6)
    for name, grad in grads.items():
        torch.testing.assert_close(grads_cp[name], grad, rtol=1e-5, atol=1e-7, msg=name)


def test_estimate_parts_add_up_and_match_a_real_cpu_step(estimate):
    parts = estimate["peak_parts"]
    assert estimate["peak"] == sum(parts.values())
    assert estimate["step_rise"] == estimate["peak"] - estimate["before_step"]
    tensors = list(build_model(small_config()).parameters())
    parameters = sum(p.numel() for p in tensors) * 4
    assert parts["Parameter"] == parameters and parts["Gradient"] == parameters  # fp32, every parameter trained
    assert parts["Optstate"] == 2 * parameters + 4 * len(tensors)  # AdamW's two moments and a step count each
    assert parts["Activation"] > parameters  # the activations dominate a step of OCFNet
    measured = measure_training_memory(small_config(), threads=1)
    # estimate / measured over the step: measured 0.99-1.01 (tiny at 64 x 112 and 32 x 64, 1 and 2
    # threads, AMD EPYC); the resident set also holds oneDNN's scratch and the allocator's pages
    assert 0.75 < estimate["step_rise"] / measured["step_rise"] < 1.25, (estimate, measured)


def test_checkpointing_and_bf16_lower_the_estimated_peak(estimate, capsys, tmp_path):
    assert main(["profile", "--config", "tiny", "--no-train-step", "--memory", "--json", str(tmp_path / "p.json"),
                 "model.image_size=[32,64]", "model.checkpointing=true"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("training memory per GPU")]
    assert len(lines) == 2 and "32" in lines[0] and "bf16-mixed" in lines[1], lines
    memory = json.loads((tmp_path / "p.json").read_text())["training_memory"]
    checkpointed, bf16 = memory["32"], memory["bf16-mixed"]
    assert checkpointed["checkpointing"] and bf16["precision"] == "bf16-mixed"
    for line, result in zip(lines, (checkpointed, bf16)):
        assert float(line.split("GiB")[0].split()[-1]) == pytest.approx(result["peak"] / GiB, abs=0.06)  # (0.1 GiB)
    # activations x0.63 with the blocks recomputed, x0.67 of that again in bf16 (this config; shapes
    # only, the same on every CPU)
    assert checkpointed["peak_parts"]["Activation"] < 0.75 * estimate["peak_parts"]["Activation"]
    assert bf16["peak_parts"]["Activation"] < 0.8 * checkpointed["peak_parts"]["Activation"]


def test_fits_leaves_room_for_the_cuda_context_and_fragmentation():
    assert fits(30 * GiB, 40) and not fits(37 * GiB, 40) and not fits(40 * GiB, 40)
    with pytest.raises(ValueError, match="precision"):
        estimate_training_memory(small_config(), precision="16")
