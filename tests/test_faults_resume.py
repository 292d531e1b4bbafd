"""Faults in training: a run killed at any step and resumed gives the uninterrupted run's
losses at every later step (several batches per epoch; kills inside an epoch, at its last batch,
during validation, after it); checkpoint retention (last + best)."""

from __future__ import annotations

import lightning as L
import pytest
import torch
from test_data import make_built_root
from test_engine import ENGINE_GRID, StepLosses, _train, engine_config

STEPS = 9  # 3 epochs of 3 batches


class StepEpochs(StepLosses):
    """Also records the epoch each optimizer step was logged under."""

    def __init__(self):
        super().__init__()
        self.epochs = {}

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        super().on_train_batch_end(trainer, module, outputs, batch, batch_idx)
        self.epochs[trainer.global_step] = trainer.current_epoch


class Killed(Exception):
    """Stands for a SIGKILL: nothing after it runs (no final checkpoint)."""


class KillAt(L.Callback):
    """Raises ``Killed`` when ``hook`` is reached with ``global_step == step``."""

    def __init__(self, hook: str, step: int):
        self.hook, self.step = hook, step

    def _check(self, trainer, hook):
        if hook == self.hook and trainer.global_step == self.step:
            self.act()

    def act(self):
        raise Killed(f"{self.hook} at step {self.step}")

    def on_train_batch_start(self, trainer, *args):
        self._check(trainer, "on_train_batch_start")

    def on_validation_start(self, trainer, *args):
        self._check(trainer, "on_validation_start")

    def on_train_epoch_end(self, trainer, *args):
        self._check(trainer, "on_train_epoch_end")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    built = tmp_path_factory.mktemp("resume") / "built"
    make_built_root(built, num_sequences=3, grid=ENGINE_GRID, box_size=(2.0, 2.4, 1.2))
    return built


def _config(every: int = 1, *overrides):
    return engine_config(f"trainer.max_steps={STEPS}", "trainer.max_epochs=-1", "optim.warmup_steps=3",
                         f"trainer.checkpoint_every_n_steps={every}", "trainer.deterministic=true",
                         "trainer.precise_bn_batches=1", *overrides)  # precise BN reads the loader at epoch ends


@pytest.fixture(scope="module")
def full_losses(root, tmp_path_factory):
    losses = StepEpochs()
    result = _train(_config(), root, tmp_path_factory.mktemp("full"), callbacks=[losses])
    assert result["global_step"] == STEPS and sorted(losses.losses) == list(range(1, STEPS + 1))
    assert [losses.epochs[step] for step in range(1, STEPS + 1)] == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    return losses


@pytest.mark.parametrize("hook, step, every, saved, extra", [
    pytest.param("on_train_batch_start", 4, 1, 4, (), id="T4 inside an epoch"),
    pytest.param("on_train_batch_start", 5, 2, 4, (), id="T4 inside an epoch, last checkpoint two steps back"),
    pytest.param("on_validation_start", 3, 1, 3, (), id="T5 after the last batch, before validation"),
    pytest.param("on_train_epoch_end", 6, 0, 6, (), id="T6 after validation, before the epoch ends"),
    pytest.param("on_train_batch_start", 6, 1, 6, (), id="T7 after the epoch ended"),
    pytest.param("on_train_batch_start", 6, 0, 6, ("trainer.limit_val_batches=0",), id="T7 without validation"),
    pytest.param("on_train_epoch_end", 6, 0, 6, ("trainer.limit_val_batches=0",), id="T6 without validation"),
])
def test_killed_and_resumed_run_has_the_same_losses(root, full_losses, tmp_path, hook, step, every, saved, extra):
    with pytest.raises(Killed):
        _train(_config(every, *extra), root, tmp_path, callbacks=[KillAt(hook, step)])
    last = tmp_path / "checkpoints" / "last.ckpt"
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == saved
    resumed = StepEpochs()
    result = _train(_config(every, *extra), root, tmp_path, resume="last", callbacks=[resumed])
    assert result["global_step"] == STEPS
    assert sorted(resumed.losses) == list(range(saved + 1, STEPS + 1))
    for later in resumed.losses:  # the same loss, logged under the same epoch
        assert resumed.losses[later] == pytest.approx(full_losses.losses[later], rel=1e-6, abs=1e-7), later
        assert resumed.epochs[later] == full_losses.epochs[later], later


def test_retention_keeps_last_and_best(root, tmp_path):
    """T8: last.ckpt and the trainer.keep best epochs, not every epoch."""
    _train(_config(0), root, tmp_path / "default")
    kept = sorted(p.name for p in (tmp_path / "default" / "checkpoints").iterdir())
    assert len(kept) == 2 and "last.ckpt" in kept and kept[0].startswith("epoch")
    _train(_config(0, "trainer.keep=2"), root, tmp_path / "two")
    assert len(list((tmp_path / "two" / "checkpoints").glob("epoch*.ckpt"))) == 2
    _train(_config(0, "trainer.keep=-1"), root, tmp_path / "all")
    assert len(list((tmp_path / "all" / "checkpoints").glob("epoch*.ckpt"))) == 3


def test_resume_from_a_bad_checkpoint_is_one_clear_error(root, tmp_path):
    """T1-T3: a truncated checkpoint, another task's, another model's: one line naming the file."""
    from cam4docc.config import ConfigError

    _train(_config(0, "trainer.max_steps=1"), root, tmp_path / "run")
    good = tmp_path / "run" / "checkpoints" / "last.ckpt"
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    raw = torch.load(good, map_location="cpu", weights_only=True)
    raw["cam4docc"]["config"]["task"] = 3
    raw["cam4docc"]["config"]["model"]["num_classes"] = 3
    torch.save(raw, tmp_path / "task3.ckpt")
    for path, pattern in ((truncated, "truncated.ckpt: cannot read it"),
                          (tmp_path / "task3.ckpt", "a checkpoint of task 3, this run trains task 1")):
        with pytest.raises(ConfigError, match=pattern):
            _train(_config(0), root, tmp_path / "resumed", resume=str(path))
    with pytest.raises(ConfigError, match=r"last.ckpt: its model.flow has shape \(3, 3, 8, 8, 2\), this run's model "
                                          r"\(3, 3, 4, 4, 1\)"):
        _train(_config(0, "model.voxel_factor=8"), root, tmp_path / "run", resume="last")


def test_a_run_killed_while_saving_keeps_its_last_checkpoint(tmp_path, monkeypatch):
    """T9: Lightning writes a checkpoint in place; a kill half-way through left a truncated last.ckpt."""
    import pathlib

    from cam4docc.engine.resume import AtomicCheckpointIO

    last = tmp_path / "last.ckpt"
    AtomicCheckpointIO().save_checkpoint({"step": 1}, last)

    def killed_half_way(path, data):
        with open(path, "wb") as handle:
            handle.write(bytes(data)[: len(data) // 2])
        raise Killed("while saving")

    monkeypatch.setattr(pathlib.Path, "write_bytes", killed_half_way)
    with pytest.raises(Killed):
        AtomicCheckpointIO().save_checkpoint({"step": 2}, last)
    assert torch.load(last, weights_only=True) == {"step": 1} and [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]


def test_sigkill_inside_an_epoch_then_resume_is_exact(root, full_losses, tmp_path):
    """T4 with a real SIGKILL (no handler runs) of a training process after step 5."""
    import os
    import signal
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        import lightning as L
        from test_faults_resume import _config
        from test_engine import _train

        class SigKill(L.Callback):
            def on_train_batch_start(self, trainer, *args):
                if trainer.global_step == 5:
                    os.kill(os.getpid(), signal.SIGKILL)

        _train(_config(1), {str(root)!r}, {str(tmp_path)!r}, callbacks=[SigKill()])
    """)
    killed = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=300,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr.decode()[-2000:]
    resumed = StepEpochs()
    _train(_config(1), root, tmp_path, resume="last", callbacks=[resumed])
    assert sorted(resumed.losses) == list(range(6, STEPS + 1))
    for later in resumed.losses:
        assert resumed.losses[later] == pytest.approx(full_losses.losses[later], rel=1e-6, abs=1e-7), later


def _untrained_checkpoint(root, path, poison: bool = False):
    """A checkpoint of the untrained tiny model on ``root``'s grid (``poison``: one occupancy weight
    NaN, as a diverged run leaves it)."""
    from test_data import CAMERAS

    from cam4docc.config import to_dict
    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.train import adopt_built_grid
    from cam4docc.models import build_model

    config = adopt_built_grid(load_experiment("tiny", [
        "model.image_size=[16, 32]", f"model.cameras={list(CAMERAS)}", "model.num_past=1", "model.num_future=2",
        "model.voxel_factor=2", "model.depth_bins=[0.5, 8.5, 1.0]", "model.voxel_encoder_strides=[1, 1, 2, 2]"]), root)
    torch.manual_seed(0)
    state = build_model(config.model).state_dict()
    if poison:
        name = next(k for k, v in state.items() if v.is_floating_point() and "occupancy" in k)
        state[name] = torch.full_like(state[name], float("nan"))
    torch.save({"state_dict": {f"model.{k}": v for k, v in state.items()}, "cam4docc": {"config": to_dict(config)}},
               path)
    return path


def test_predict_stops_on_non_finite_outputs(root, tmp_path):
    """R31: a checkpoint whose forecast is NaN (a diverged run) is not written as an argmax of NaN."""
    from cam4docc.engine.predict import predict

    checkpoint = _untrained_checkpoint(root, tmp_path / "diverged.ckpt", poison=True)
    with pytest.raises(ValueError, match="diverged.ckpt: non-finite occupancy logits or flow on sequence 'scene-0000"):
        predict(str(checkpoint), str(root), str(tmp_path / "pred"), split="train", workers=0)
    assert not list((tmp_path / "pred").glob("*.npz"))


def test_predict_resume_forecasts_only_what_a_stopped_run_left(root, tmp_path, monkeypatch):
    """A predict killed after its first file, resumed: the other sequences are forecast, the kept
    file is not rewritten, and the folder equals an uninterrupted run's; a resume with another
    decision rule, without a record of the settings, or with --overwrite is refused."""
    from cam4docc import io
    from cam4docc.engine.predict import predict
    from cam4docc.errors import UserError

    checkpoint = str(_untrained_checkpoint(root, tmp_path / "model.ckpt"))
    whole = predict(checkpoint, str(root), str(tmp_path / "whole"), split="train", workers=0)
    write = io.write_sparse_prediction
    written = []

    def killed_after_one(out, sequence_id, forecast):
        if written:
            raise Killed
        written.append(sequence_id)
        return write(out, sequence_id, forecast)

    monkeypatch.setattr(io, "write_sparse_prediction", killed_after_one)
    pred = tmp_path / "pred"
    with pytest.raises(Killed):
        predict(checkpoint, str(root), str(pred), split="train", workers=0)
    monkeypatch.setattr(io, "write_sparse_prediction", write)
    kept = io.predictions.prediction_path(pred, written[0])
    stamp = kept.stat().st_mtime_ns
    with pytest.raises(UserError, match=r"other settings \(model.logit_adjustment\)"):
        predict(checkpoint, str(root), str(pred), split="train", workers=0, logit_adjustment=1.0, resume=True)
    with pytest.raises(UserError, match="--resume keeps"):
        predict(checkpoint, str(root), str(pred), split="train", workers=0, resume=True, overwrite=True)
    resumed = predict(checkpoint, str(root), str(pred), split="train", workers=0, resume=True)
    assert (resumed["sequences"], resumed["kept"], resumed["status"]) == (whole["sequences"] - 1, 1, "complete")
    assert kept.stat().st_mtime_ns == stamp
    for sequence_id in io.list_sequences(root, "train"):
        assert (io.predictions.prediction_path(pred, sequence_id).read_bytes()
                == io.predictions.prediction_path(tmp_path / "whole", sequence_id).read_bytes()), sequence_id
    (pred / "result.json").unlink()
    with pytest.raises(UserError, match="result.json: missing"):
        predict(checkpoint, str(root), str(pred), split="train", workers=0, resume=True)


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_with_augmentation_is_exact(root, full_losses, tmp_path, workers):
    """T10: random crops and scales (data.augment), in the main process or in loader workers."""
    augmented = (f"data.workers={workers}", "data.augment=true")
    full = StepEpochs()
    _train(_config(1, *augmented), root, tmp_path / "full", callbacks=[full])
    assert full.losses[STEPS] != pytest.approx(full_losses.losses[STEPS], rel=1e-4)  # the crops change the losses
    with pytest.raises(Killed):
        _train(_config(1, *augmented), root, tmp_path / "run", callbacks=[KillAt("on_train_batch_start", 4)])
    resumed = StepEpochs()
    _train(_config(1, *augmented), root, tmp_path / "run", resume="last", callbacks=[resumed])
    assert sorted(resumed.losses) == list(range(5, STEPS + 1))
    for later in resumed.losses:
        assert resumed.losses[later] == pytest.approx(full.losses[later], rel=1e-6, abs=1e-7), later
