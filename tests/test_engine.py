"""Training engine: schedule, checkpoints (weights_only), resume, non-finite losses, the CLI.

Mechanics use ``ContractModel``, a few-parameter model that obeys the model contract (batch in,
occupancy logits / flow / depth logits out) so these tests stay fast; the overfitting test in
test_engine_overfit.py trains the real tiny OCFNet."""

from __future__ import annotations

import json
import math

import lightning as L
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from test_data import CAMERAS, make_built_root
from torch import nn

from cam4docc.config import ConfigError
from cam4docc.engine.config import ExperimentConfig, load_experiment
from cam4docc.engine.module import NonFiniteLossError, OCFNetModule, cosine_with_warmup, load_checkpoint
from cam4docc.engine.train import train
from cam4docc.geometry import VoxelGrid

ENGINE_GRID = VoxelGrid((-3.2, -3.2, -0.8), (3.2, 3.2, 0.8), 0.2)  # 32 x 32 x 8 -> 8 x 8 x 2 at factor 4


class ContractModel(nn.Module):
    """Per-voxel logits and flow as free parameters plus an image-conditioned bias (so the
    image path gets gradients): the model contract at a few thousand parameters."""

    def __init__(self, config: ExperimentConfig):
        super().__init__()
        m = config.model
        shape = m.voxel_grid().shape
        # BatchNorm: a skipped step must not move its running statistics either
        self.image_encoder = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.BatchNorm2d(4), nn.ReLU())
        self.mix = nn.Linear(4, m.num_classes)
        self.occupancy = nn.Parameter(torch.zeros(m.num_output_frames, m.num_classes, *shape))
        self.flow = nn.Parameter(torch.zeros(m.num_output_frames, 3, *shape))
        self.depth_bins = m.num_depth_bins
        self.feature_size = m.feature_size

    def forward(self, batch):
        images = batch["images"]
        b = images.shape[0]
        features = self.image_encoder(images.flatten(0, 2)).mean(dim=(2, 3)).view(b, -1, 4).mean(1)
        logits = self.occupancy[None] + self.mix(features)[:, None, :, None, None, None]
        depth = torch.zeros(b, images.shape[2], self.depth_bins, *self.feature_size, device=images.device)
        return {"occupancy_logits": logits, "flow": self.flow[None].expand(b, -1, -1, -1, -1, -1),
                "depth_logits": depth + features.mean()}


class ContractLoss(nn.Module):
    """CE (ignore 255) + masked smooth-L1 flow; NaN for the sequences in ``poison``."""

    def __init__(self, poison=()):
        super().__init__()
        self.poison = set(poison)

    def forward(self, outputs, batch):
        logits = outputs["occupancy_logits"]
        occupancy = F.cross_entropy(logits.transpose(1, 2), batch["labels"], ignore_index=255)
        mask = batch["flow_mask"][:, :, None].expand_as(outputs["flow"])
        flow = F.smooth_l1_loss(outputs["flow"][mask], batch["flow"][mask]) if mask.any() else logits.sum() * 0
        total = 0.5 * occupancy + 0.05 * flow
        if self.poison & set(batch["sequence_id"]):
            total = total * float("nan")
        return {"total": total, "occupancy": occupancy, "flow": flow}


def engine_config(*overrides: str) -> ExperimentConfig:
    return load_experiment(None, [
        "model.image_size=[16, 32]", f"model.cameras={list(CAMERAS)}", "model.num_past=1", "model.num_future=2",
        "model.voxel_factor=4", "model.feature_stride=8", "model.grid.lower=[-3.2, -3.2, -0.8]",
        "model.grid.upper=[3.2, 3.2, 0.8]", "data.workers=0", "data.augment=false",
        "trainer.accelerator=cpu", "trainer.devices=1", "trainer.progress_bar=false", "trainer.log_every_n_steps=1",
        "optim.warmup_steps=2", "optim.lr=0.05", *overrides,
    ])


class StepLosses(L.Callback):
    """Records the training loss of every optimizer step (by global step)."""

    def __init__(self):
        self.losses = {}

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        if outputs and "loss" in outputs:  # a skipped batch has no loss
            self.losses[trainer.global_step] = float(outputs["loss"])


class StopAfter(L.Callback):
    """Ends training after ``epochs`` epochs (the schedule still spans the configured run)."""

    def __init__(self, epochs):
        self.epochs = epochs

    def on_train_epoch_end(self, trainer, module):
        if trainer.current_epoch + 1 >= self.epochs:
            trainer.should_stop = True


@pytest.fixture(autouse=True)
def single_thread():
    """One intra-op thread: on a shared, loaded CPU, OpenMP's spinning threads make these
    tiny convolutions 10-30 x slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def root(tmp_path):
    make_built_root(tmp_path / "built", num_sequences=1, grid=ENGINE_GRID, box_size=(2.0, 2.4, 1.2))
    return tmp_path / "built"


def _train(config, root, out, resume=None, poison=(), callbacks=()):
    torch.manual_seed(0)  # the same initial weights in every run
    model = ContractModel(config)
    return train(config, root, out, resume=resume, callbacks=callbacks, model=model, loss=ContractLoss(poison))


# --------------------------------------------------------------------------- config and schedule
def test_schedule_warms_up_then_decays():
    factors = [cosine_with_warmup(s, 10, 110, 0.001, 0.01) for s in range(0, 130)]
    assert factors[0] == pytest.approx(0.001) and factors[10] == pytest.approx(1.0)
    assert all(a < b for a, b in zip(factors[:10], factors[1:11]))
    assert all(a >= b for a, b in zip(factors[10:110], factors[11:111]))
    assert factors[110] == pytest.approx(0.01) and factors[129] == pytest.approx(0.01)
    assert cosine_with_warmup(5, 0, 10, 0.0, 0.0) == pytest.approx(0.5)


def test_num_classes_follows_task_and_bad_values_fail():
    assert load_experiment(None, ["task=3"]).model.num_classes == 3
    assert load_experiment(None, ["task=2"]).model.num_classes == 2
    with pytest.raises(ConfigError, match="num_classes"):
        load_experiment(None, ["task=1", "model.num_classes=3"])
    with pytest.raises(ConfigError, match="task"):
        load_experiment(None, ["task=5"])
    with pytest.raises(ConfigError, match="nonfinite=skip"):
        load_experiment(None, ["trainer.nonfinite=skip", "trainer.precision=16-mixed"])


@pytest.mark.parametrize("preset", ["paper", "tiny", "efficient"])
def test_experiment_presets_load(preset):
    config = load_experiment(preset, ["task=4"])
    assert config.model.num_classes == 3 and config.optim.weight_decay == pytest.approx(0.01)
    if preset != "tiny":
        assert config.optim.lr == pytest.approx(3e-4) and config.trainer.max_epochs == 15
        assert config.trainer.precision == "bf16-mixed" and config.data.resize_jitter == (-0.06, 0.11)
    assert config.trainer.sync_batchnorm == (preset != "tiny")  # the reference's SyncBN on GPUs


def test_backbone_parameters_get_a_tenth_of_the_lr():
    config = engine_config("optim.backbone_prefix=image_encoder")
    module = OCFNetModule(config, ContractModel(config), ContractLoss())
    module.trainer = L.Trainer(max_steps=10, logger=False, enable_checkpointing=False, accelerator="cpu")
    optimizer = module.configure_optimizers()["optimizer"]
    lrs = {group["name"]: group["initial_lr"] for group in optimizer.param_groups}
    assert lrs == {"model": pytest.approx(0.05), "backbone": pytest.approx(0.005)}
    backbone = {id(p) for p in module.model.image_encoder.parameters()}
    assert {id(p) for p in optimizer.param_groups[1]["params"]} == backbone


# --------------------------------------------------------------------------- checkpoints and resume
def test_checkpoint_loads_weights_only_and_resume_gives_same_next_losses(root, tmp_path):
    config = engine_config("trainer.max_epochs=4")
    full = StepLosses()
    result = _train(config, root, tmp_path / "full", callbacks=[full])
    assert result["status"] == "finished" and result["global_step"] == 4
    written = json.loads((tmp_path / "full" / "result.json").read_text())
    assert written["global_step"] == 4 and (tmp_path / "full" / "config.yaml").is_file()
    assert (tmp_path / "full" / "logs" / "version_0" / "metrics.csv").is_file()
    assert "val/IoU_c_GMO" in written["metrics"] and "train/total" in written["metrics"]

    first = engine_config("trainer.max_epochs=4", "trainer.keep=-1")  # every epoch kept: epoch001 is read below
    _train(first, root, tmp_path / "resumed", callbacks=[StopAfter(2)])
    checkpoint = tmp_path / "resumed" / "checkpoints" / "epoch001.ckpt"
    raw = torch.load(checkpoint, map_location="cpu", weights_only=True)
    assert raw["global_step"] == 2 and "optimizer_states" in raw
    loaded_config, state, _ = load_checkpoint(checkpoint)
    assert loaded_config == first and set(state) >= {"occupancy", "flow", "mix.weight"}

    resumed = StepLosses()
    _train(engine_config("trainer.max_epochs=4"), root, tmp_path / "resumed", resume=str(checkpoint),
           callbacks=[resumed])
    assert sorted(resumed.losses) == [3, 4]
    for step in (3, 4):  # step 4 depends on the restored AdamW moments and lr schedule
        assert resumed.losses[step] == pytest.approx(full.losses[step], rel=1e-6, abs=1e-7)
    assert full.losses[4] < full.losses[1]  # measured 0.27-0.31 vs 0.34-0.42 (seeds 0-2, mkldnn on/off; one thread)
    # "--resume" without a value continues from OUT/checkpoints/last.ckpt
    more = StepLosses()
    _train(engine_config("trainer.max_epochs=5"), root, tmp_path / "resumed", resume="last", callbacks=[more])
    assert sorted(more.losses) == [5]
    assert (tmp_path / "resumed" / "logs" / "version_2" / "metrics.csv").is_file()  # earlier logs kept


def test_bad_resume_path_and_wrong_sequence_length(root, tmp_path):
    from cam4docc.cli import UserError

    with pytest.raises(UserError, match="no checkpoint"):
        _train(engine_config(), root, tmp_path / "x", resume=str(tmp_path / "nope.ckpt"))
    with pytest.raises(ConfigError, match="Np=1"):
        _train(engine_config("model.num_past=2"), root, tmp_path / "y")
    with pytest.raises(ConfigError, match="SyncBatchNorm runs on GPUs only"):
        engine_config("trainer.sync_batchnorm=true")
    if not torch.cuda.is_available():  # "auto" lands on the CPU: refused before any step
        with pytest.raises(UserError, match="SyncBatchNorm runs on GPUs only"):
            _train(engine_config("trainer.accelerator=auto", "trainer.sync_batchnorm=true"), root, tmp_path / "z")


# --------------------------------------------------------------------------- non-finite losses
def test_nonfinite_loss_stops_naming_step_and_sequences(root, tmp_path):
    config = engine_config("trainer.max_epochs=2")
    with pytest.raises(NonFiniteLossError, match=r"step 0 .*scene-0000_0000"):
        _train(config, root, tmp_path / "stop", poison=["scene-0000_0000"])
    result = json.loads((tmp_path / "stop" / "result.json").read_text())
    assert result["status"] == "nonfinite" and "scene-0000_0000" in result["message"]


def test_nonfinite_loss_skipped_and_counted(tmp_path):
    make_built_root(tmp_path / "built", num_sequences=3, grid=ENGINE_GRID, box_size=(2.0, 2.4, 1.2))
    config = engine_config("trainer.max_epochs=2", "trainer.nonfinite=skip")
    losses = StepLosses()
    model = ContractModel(config)
    result = train(config, tmp_path / "built", tmp_path / "skip", model=model,
                   loss=ContractLoss(["scene-0001_0000"]), callbacks=[losses])
    assert result["skipped_batches"] == 2  # once per epoch
    assert len(losses.losses) == 4  # 3 batches x 2 epochs, minus the skipped ones
    assert all(math.isfinite(v) for v in losses.losses.values())
    assert all(torch.isfinite(p).all() for p in model.parameters())
    # a skipped batch changes no weight: with every batch poisoned, training is a no-op
    torch.manual_seed(0)
    model = ContractModel(config)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    all_bad = ContractLoss([f"scene-{i:04d}_0000" for i in range(3)])
    result = train(config, tmp_path / "built", tmp_path / "skip_all", model=model, loss=all_bad)
    assert result["skipped_batches"] == 6
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_precise_batch_norm_averages_batch_statistics():
    from cam4docc.engine.module import recompute_batch_norm_statistics

    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv3d(2, 3, 1), nn.BatchNorm3d(3), nn.ReLU(), nn.BatchNorm3d(3))
    batches = [torch.randn(2, 2, 4, 4, 3) * (i + 1) + i for i in range(3)]
    model.eval()
    assert recompute_batch_norm_statistics(model, batches, model) == 3
    assert not model.training and model[1].momentum == 0.1
    with torch.no_grad():
        features = [model[0](b) for b in batches]
    means = torch.stack([f.mean(dim=(0, 2, 3, 4)) for f in features]).mean(0)
    variances = torch.stack([f.var(dim=(0, 2, 3, 4), unbiased=True) for f in features]).mean(0)
    torch.testing.assert_close(model[1].running_mean, means)
    torch.testing.assert_close(model[1].running_var, variances)
    assert recompute_batch_norm_statistics(nn.Linear(2, 2), batches, lambda b: None) == 0


def test_precise_batch_norm_forwards_build_no_autograd_graph():
    from cam4docc.engine.module import recompute_batch_norm_statistics

    model = nn.Sequential(nn.Conv3d(2, 3, 1), nn.BatchNorm3d(3))
    seen = []

    def forward(batch):
        output = model(batch)
        seen.append((torch.is_grad_enabled(), output.requires_grad))

    assert recompute_batch_norm_statistics(model, [torch.randn(2, 2, 4, 4, 3)] * 2, forward) == 2
    assert seen == [(False, False)] * 2 and torch.is_grad_enabled()


def test_forecast_to_grid_gives_metres_on_predicted_gmo_only():
    from cam4docc.engine.predict import forecast_to_grid

    config = engine_config("model.voxel_factor=2")  # model voxels 0.4 m: 16 x 16 x 4
    logits = torch.zeros(3, 2, 16, 16, 4)
    logits[:, 0] = 5.0
    logits[:, 0, 4:8, 4:8, :] = 0.0
    logits[:, 1, 4:8, 4:8, :] = 10.0  # GMO in a 4 x 4 block column, sharp enough to keep its edges
    flow = torch.zeros(3, 3, 16, 16, 4)
    flow[:, 0] = -1.0  # one model voxel backwards along x everywhere
    occupancy, metres = forecast_to_grid(logits, flow, config, ENGINE_GRID.shape)
    assert occupancy.shape == (3, 32, 32, 8) and occupancy.dtype == np.uint8
    assert metres.shape == (3, 3, 32, 32, 8)
    gmo = occupancy == 1
    assert gmo[:, 8:16, 8:16].all() and gmo.sum() == 3 * 8 * 8 * 8  # the same blocks at 0.2 m
    np.testing.assert_allclose(metres[:, 0][gmo], -0.4, rtol=1e-6)
    assert not metres[:, :, ~gmo[0]].any()
    occupancy_only, none = forecast_to_grid(logits, None, config, ENGINE_GRID.shape)
    assert none is None and np.array_equal(occupancy_only, occupancy)


class InfiniteGradient(torch.autograd.Function):
    """Identity forward, infinite gradient backward: a finite loss with an overflowing gradient."""

    @staticmethod
    def forward(ctx, x):
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        return torch.full_like(grad, float("inf"))


class OverflowLoss(ContractLoss):
    def forward(self, outputs, batch):
        losses = super().forward(outputs, batch)
        losses["total"] = losses["total"] + InfiniteGradient.apply(outputs["occupancy_logits"].sum()) * 0
        return losses


def test_nonfinite_gradient_stops_or_is_skipped(root, tmp_path):
    config = engine_config("trainer.max_epochs=2")
    torch.manual_seed(0)
    with pytest.raises(NonFiniteLossError, match=r"gradient norm .*step 0 .*scene-0000_0000"):
        train(config, root, tmp_path / "stop", model=ContractModel(config), loss=OverflowLoss())
    skip = engine_config("trainer.max_epochs=2", "trainer.nonfinite=skip")
    model = ContractModel(skip)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    result = train(skip, root, tmp_path / "skip", model=model, loss=OverflowLoss())
    assert result["skipped_batches"] == 2
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


# --------------------------------------------------------------------------- wall clock and CLI
def test_max_minutes_stops_training(root, tmp_path):
    config = engine_config("trainer.max_epochs=100000", "trainer.max_minutes=0.02")
    result = _train(config, root, tmp_path / "timed")
    assert result["status"] == "time_limit"
    assert 0 < result["global_step"] < 100000 and result["elapsed_s"] < 30
    assert (tmp_path / "timed" / "checkpoints" / "last.ckpt").is_file()


def test_cli_reports_errors_in_one_line(root, tmp_path, capsys):
    from cam4docc.cli import main

    code = main(["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    assert code == 2
    assert "index.json" in capsys.readouterr().err
