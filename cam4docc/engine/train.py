"""``cam4docc train --config CFG --data BUILT [--out DIR] [--resume [CKPT]] [key=value ...]``.

Trains OCFNet with PyTorch Lightning: checkpoints every epoch (``OUT/checkpoints/``, plus
``last.ckpt``), CSV or TensorBoard logs (``OUT/logs/``), a progress bar, DDP across GPUs and
nodes (``trainer.devices``, ``trainer.num_nodes``; under ``torchrun`` each process runs this
command), a wall-clock budget (``trainer.max_minutes``). Writes ``OUT/config.yaml`` (the
resolved config) and ``OUT/result.json``. SIGTERM, SIGINT and SIGUSR1 stop it with a
checkpoint of the current step and exit status 128 + the signal (``engine/preempt.py``).
See docs/training.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import logging
import os
import signal
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import lightning as L
import torch
from lightning.pytorch.utilities.exceptions import SIGTERMException
from torch import nn

from cam4docc import io
from cam4docc.arguments import add_data, add_overrides
from cam4docc.config import GridConfig, save_config
from cam4docc.engine.config import ExperimentConfig, load_experiment
from cam4docc.engine.module import NonFiniteLossError, OccupancyDataModule, OCFNetModule, PreciseBatchNorm
from cam4docc.engine.preempt import StopOnSignal, StopSignals
from cam4docc.engine.resume import AtomicCheckpointIO, LastCheckpoint, check_resume_checkpoint, checkpoint_callbacks
from cam4docc.errors import Interrupted, UserError
from cam4docc.io.atomic import atomic_write_json


class _NoLightningAdverts(logging.Filter):
    """Drops Lightning's "Tip: try installing ..." advert from every run's log (it repeats per run)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "Tip:" not in str(record.msg)


logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(_NoLightningAdverts())

EXAMPLE = "cam4docc train --config tiny --data built --out runs/tiny trainer.max_minutes=5 task=3"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="tiny", help="experiment preset (paper, tiny, efficient) or YAML path")
    add_data(parser)
    parser.add_argument("--out", default=None, help="run folder (default: runs/<config>-<time>)")
    parser.add_argument("--resume", nargs="?", const="last", default=None, metavar="CKPT",
                        help="continue from a checkpoint (no value: OUT/checkpoints/last.ckpt; 'auto': from "
                             "that one if it exists, else from the start, as a requeued job does)")
    parser.add_argument("--allow-partial", action="store_true",
                        help="accept a built root whose build did not finish or skipped sequences")
    add_overrides(parser, [f.name for f in dataclasses.fields(ExperimentConfig)], "trainer.max_minutes=5")


def run(args: argparse.Namespace) -> int:
    from cam4docc.io.build_check import check_complete_build

    config = load_experiment(args.config, args.overrides)
    check_complete_build(args.data, allow_partial=args.allow_partial)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else Path("runs") / f"{Path(str(args.config)).stem}-{stamp}"
    try:
        result = train(config, args.data, out, resume=args.resume)
    except (NonFiniteLossError, ValueError) as error:  # ValueError: DataError, LabelFormatError, ... of the data layer
        raise UserError(str(error)) from error
    print(f"{result['status']}: {result['global_step']} steps, {result['epochs']} epochs; "
          f"checkpoint {result['checkpoint']}; result {out / 'result.json'}")
    return 0


def is_global_zero() -> bool:
    """True in the process that writes files (rank 0 under torchrun / SLURM, else always)."""
    return int(os.environ.get("RANK", os.environ.get("SLURM_PROCID", "0"))) == 0


def adopt_built_grid(config: ExperimentConfig, root: str | os.PathLike) -> ExperimentConfig:
    """The model's grid follows the built root (like num_classes follows the task); the
    built root's Np / Nf must equal the model's."""
    from cam4docc.config import ConfigError

    index = io.read_index(root)
    if (index.num_past, index.num_future) != (config.model.num_past, config.model.num_future):
        raise ConfigError(
            f"{root}: built with Np={index.num_past}, Nf={index.num_future}; the model has "
            f"model.num_past={config.model.num_past}, model.num_future={config.model.num_future}"
        )
    grid = GridConfig(tuple(index.grid.lower), tuple(index.grid.upper), float(index.grid.voxel_size))
    if (tuple(config.model.grid.lower), tuple(config.model.grid.upper), config.model.grid.voxel_size) != (
        grid.lower, grid.upper, grid.voxel_size
    ):
        if is_global_zero():
            print(f"note: model.grid set to the built root's grid {grid}")
        config.model.grid = grid
        config.model.__post_init__()  # re-check voxel_factor against the new grid
    return config


def train(
    config: ExperimentConfig,
    data_root: str | os.PathLike,
    out: str | os.PathLike,
    resume: str | None = None,
    callbacks: Sequence[L.Callback] = (),
    model: nn.Module | None = None,
    loss: Callable | None = None,
) -> dict[str, Any]:
    """Train; returns (and writes to ``OUT/result.json``) status, steps, epochs, last losses
    and validation IoU. ``resume``: a checkpoint path or ``"last"`` (OUT/checkpoints/last.ckpt).
    A stop signal raises ``Interrupted`` after writing ``last.ckpt`` and result.json (status
    ``interrupted``; engine/preempt.py)."""

    with StopSignals() as signals:
        return _run_training(config, data_root, Path(out), resume, callbacks, model, loss, signals)


def _run_training(config: ExperimentConfig, data_root: str | os.PathLike, out: Path, resume: str | None,
                  callbacks: Sequence[L.Callback], model: nn.Module | None, loss: Callable | None,
                  signals: StopSignals) -> dict[str, Any]:
    config = adopt_built_grid(config, data_root)
    ckpt_path = resume_path(resume, out / "checkpoints")
    if is_global_zero():
        out.mkdir(parents=True, exist_ok=True)
        save_config(config, out / "config.yaml")
    L.seed_everything(config.trainer.seed, workers=True, verbose=False)
    data = OccupancyDataModule(config, data_root)
    if len(data.dataset(config.data.train_split, train=True)) == 0:
        raise UserError(f"{data_root}: no sequences in split {config.data.train_split!r}")
    has_val = data.has_split(config.data.val_split) and config.trainer.limit_val_batches != 0
    module = OCFNetModule(config, model=model, loss=loss)
    if ckpt_path is not None:
        check_resume_checkpoint(ckpt_path, module, config.task)
    trainer = make_trainer(config, out, has_val, callbacks, signals)
    started = time.time()
    try:
        # weights_only=True: our checkpoints hold only tensors and plain values, and resuming
        # never unpickles code from a file
        trainer.fit(module, datamodule=data, ckpt_path=ckpt_path, weights_only=True if ckpt_path else None)
    except NonFiniteLossError as error:
        _write_result(trainer, module, out, "nonfinite", started, message=str(error))
        raise
    except (Interrupted, SIGTERMException) as stop:  # SIGTERMException: Lightning's, should its handler win a race
        raise _interrupted(trainer, module, out, started, getattr(stop, "signum", signal.SIGTERM)) from None
    status = "time_limit" if _time_is_up(trainer) else "finished"  # a signal after the last step changes nothing
    last = out / "checkpoints" / "last.ckpt"
    trainer.save_checkpoint(last, weights_only=False)  # the full newest state, also after a stop mid-epoch
    return _write_result(trainer, module, out, status, started, checkpoint=str(last))


def _interrupted(trainer: L.Trainer, module: OCFNetModule, out: Path, started: float, signum: int) -> Interrupted:
    """Write result.json of a run a signal stopped; the ``Interrupted`` that says where it stands."""
    last = next(c for c in trainer.callbacks if isinstance(c, LastCheckpoint))
    step, name = int(trainer.global_step), signal.Signals(signum).name
    saved = last.saved_step
    _write_result(trainer, module, out, "interrupted", started, signal=name, checkpoint_step=saved,
                  checkpoint=str(last.path) if last.path.is_file() else None)
    if saved == step:
        where = f"checkpoint {last.path} at step {step}; continue with --resume"
    elif last.path.is_file():  # a second signal: the step under way is lost
        where = f"no checkpoint of step {step}: {last.path} is of " + (f"step {saved}" if saved else "an earlier run")
    else:
        where = "no checkpoint yet"
    return Interrupted(signum, f"{name} at step {step}: stopped; {where} (result {out / 'result.json'})")


def resume_path(resume: str | None, checkpoint_dir: Path) -> Path | None:
    """The checkpoint to resume from (``"last"``: ``checkpoint_dir/last.ckpt``; ``"auto"``: that
    one if it exists), None for a new run."""

    if resume is None or (resume == "auto" and not (checkpoint_dir / "last.ckpt").is_file()):
        return None
    if resume == "auto":
        resume = "last"
    path = checkpoint_dir / "last.ckpt" if resume == "last" else Path(resume)
    if not path.is_file():
        raise UserError(f"--resume: no checkpoint {path}")
    return path


def make_trainer(config: ExperimentConfig, out: Path, has_val: bool, callbacks: Sequence[L.Callback] = (),
                 signals: StopSignals | None = None) -> L.Trainer:
    """The Lightning Trainer of ``config.trainer``: checkpoints in ``out/checkpoints``, logs in
    ``out/logs``, precise BN when asked, ``callbacks``, and a stop at the next exact-resume
    point after one of ``signals`` (``engine/preempt.py``)."""

    tc = config.trainer
    checkpoints = checkpoint_callbacks(out / "checkpoints", tc.keep, tc.checkpoint_every_n_steps,
                                       monitor="val/total" if has_val else None)
    if signals is not None:
        checkpoints.append(StopOnSignal(signals, next(c for c in checkpoints if isinstance(c, LastCheckpoint))))
    if tc.logger == "tensorboard":
        logger = L.pytorch.loggers.TensorBoardLogger(out, name="logs")  # logs/version_N: a resume adds one
    else:
        logger = L.pytorch.loggers.CSVLogger(out, name="logs")
    trainer = L.Trainer(
        accelerator=tc.accelerator,
        devices=tc.devices,
        num_nodes=tc.num_nodes,
        strategy=tc.strategy,
        precision=tc.precision,
        max_epochs=tc.max_epochs,
        max_steps=tc.max_steps,
        max_time=datetime.timedelta(minutes=tc.max_minutes) if tc.max_minutes else None,
        gradient_clip_val=config.optim.grad_clip,
        gradient_clip_algorithm="norm",
        accumulate_grad_batches=tc.accumulate,
        sync_batchnorm=tc.sync_batchnorm,
        log_every_n_steps=tc.log_every_n_steps,
        check_val_every_n_epoch=tc.val_every_n_epochs,
        limit_val_batches=tc.limit_val_batches if has_val else 0,
        num_sanity_val_steps=0,
        deterministic=tc.deterministic,
        enable_progress_bar=tc.progress_bar,
        enable_model_summary=False,
        default_root_dir=out,
        logger=logger,
        plugins=[AtomicCheckpointIO()],
        callbacks=[
            *checkpoints, L.pytorch.callbacks.LearningRateMonitor("step"),
            *([PreciseBatchNorm(tc.precise_bn_batches)] if tc.precise_bn_batches else []), *callbacks,
        ],
    )
    if tc.sync_batchnorm and trainer.strategy.root_device.type == "cpu":
        raise UserError("trainer.sync_batchnorm: torch's SyncBatchNorm runs on GPUs only, and this run is on the CPU; "
                        "set trainer.sync_batchnorm=false")
    return trainer


def _time_is_up(trainer: L.Trainer) -> bool:
    """True when Lightning's Timer (trainer.max_minutes) ended training."""
    for callback in trainer.callbacks:
        if isinstance(callback, L.pytorch.callbacks.Timer):
            remaining = callback.time_remaining()
            return remaining is not None and remaining <= 0
    return False


def _write_result(trainer: L.Trainer, module: OCFNetModule, out: Path, status: str, started: float,
                  **extra: Any) -> dict[str, Any]:
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if torch.is_tensor(v) and v.numel() == 1}
    result = {
        "status": status,
        "global_step": int(trainer.global_step),
        "epochs": int(trainer.current_epoch),
        "skipped_batches": int(module.skipped_batches),
        "elapsed_s": round(time.time() - started, 3),
        "world_size": int(trainer.world_size),
        "metrics": metrics,
        **extra,
    }
    if trainer.is_global_zero:
        atomic_write_json(out / "result.json", result)
    return result
