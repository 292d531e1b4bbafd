"""The LightningModule of OCFNet training, its DataModule, and the learning-rate schedule.

Optimisation (the paper's and the reference's): AdamW, lr 3e-4, weight decay 0.01, the image
trunk at 0.1 x lr, linear warm-up then cosine decay per optimizer step, gradient clipping by
global norm (set on the Trainer). A non-finite loss either stops the run with an error naming
the step and the batch's sequences, or (``trainer.nonfinite=skip``) skips the batch and counts
it; all processes of a DDP run take the same decision.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Callable

import lightning as L
import numpy as np
import torch
from torch import nn

from cam4docc import io
from cam4docc.config import to_dict
from cam4docc.data import OccupancyDataset, make_loader
from cam4docc.engine.config import ExperimentConfig

CHECKPOINT_KEY = "cam4docc"


class NonFiniteLossError(RuntimeError):
    """The training loss became NaN or infinite (``trainer.nonfinite=stop``)."""


def cosine_with_warmup(step: int, warmup: int, total: int, start_ratio: float, min_ratio: float) -> float:
    """Learning-rate factor at optimizer ``step`` (0-based): linear from ``start_ratio`` to 1
    over ``warmup`` steps, then cosine from 1 to ``min_ratio`` at ``total`` steps (held after)."""
    if warmup > 0 and step < warmup:
        return start_ratio + (1.0 - start_ratio) * step / warmup
    span = max(1, total - warmup)
    progress = min(1.0, (step - warmup) / span)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def default_model_and_loss(config: ExperimentConfig) -> tuple[nn.Module, Callable]:
    """OCFNet and its loss (Eq. 4) from the model engineer's factory."""
    from cam4docc.models import build_loss, build_model

    return build_model(config.model), build_loss(config.model)


class OCFNetModule(L.LightningModule):
    """Trains ``model(batch) -> {occupancy_logits, flow, depth_logits}`` with ``loss(outputs,
    batch) -> {total, ...}``; validation pools IoU at the model's resolution."""

    def __init__(self, config: ExperimentConfig, model: nn.Module | None = None, loss: Callable | None = None):
        super().__init__()
        self.config = config
        if model is None or loss is None:
            default_model, default_loss = default_model_and_loss(config)
            model, loss = model or default_model, loss or default_loss
        self.model = model
        self.loss = loss
        self.skipped_batches = 0
        from cam4docc.metrics import OccupancyIoU

        # eight-class outputs (data.gmo_classes=eight) are scored per category, with their union as GMO
        self.val_iou = OccupancyIoU(config.task, config.model.num_future,
                                    gmo_classes=getattr(config.data, "gmo_classes", "one"))

    def forward(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        return self.model(batch)

    # ----------------------------------------------------------------------- training
    def _norm_buffers(self) -> list[torch.Tensor]:
        return [buffer for module in batch_norms(self.model)
                for buffer in (module.running_mean, module.running_var, module.num_batches_tracked)
                if buffer is not None]

    def _restore_norm_buffers(self) -> None:
        """A skipped step must leave no trace: the forward already moved the BatchNorm running
        statistics (towards the bad batch's, possibly non-finite, values); put them back."""
        for buffer, saved in zip(self._norm_buffers(), getattr(self, "_saved_norm_buffers", [])):
            buffer.copy_(saved)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor | None:
        if self.config.trainer.nonfinite == "skip":
            self._saved_norm_buffers = [buffer.detach().clone() for buffer in self._norm_buffers()]
        outputs = self.model(batch)
        losses = self.loss(outputs, batch)
        total = losses["total"]
        finite_here = bool(torch.isfinite(total.detach()).item())
        bad_somewhere = not finite_here
        if self.trainer.world_size > 1:  # every process must take the same decision
            flag = torch.tensor(0.0 if finite_here else 1.0, device=total.device)
            bad_somewhere = float(self.trainer.strategy.reduce(flag, reduce_op="sum")) > 0
        if bad_somewhere:
            values = {k: float(v.detach()) for k, v in losses.items() if torch.is_tensor(v) and v.numel() == 1}
            where = (
                f"on batch sequences {list(batch['sequence_id'])}" if not finite_here
                else "on another process's batch"
            )
            detail = ", ".join(f"{k}={v:.4g}" for k, v in values.items())
            if self.config.trainer.nonfinite == "stop":
                raise NonFiniteLossError(
                    f"non-finite loss at training step {self.global_step} (epoch {self.current_epoch}, "
                    f"batch {batch_idx}) {where}: {detail}; set trainer.nonfinite=skip to skip such batches"
                )
            self.skipped_batches += 1
            self.log("train/skipped_batches", float(self.skipped_batches), rank_zero_only=True)
            self._restore_norm_buffers()
            return None  # Lightning skips backward and the optimizer update
        self._sequence_ids = list(batch["sequence_id"])
        batch_size = len(batch["sequence_id"])
        for name, value in losses.items():
            if torch.is_tensor(value) and value.numel() == 1:
                self.log(f"train/{name}", value.detach(), batch_size=batch_size, prog_bar=name == "total")
        return total

    def on_before_optimizer_step(self, optimizer) -> None:
        """A finite loss can still give gradients whose norm is not finite (overflow in mixed
        precision); clipping by that norm would write NaN or zero into the update. Same policy
        as a non-finite loss: stop, or drop this step's gradients (no update) and count it.
        Under DDP the gradients are already averaged, so every process decides alike. With
        16-mixed, the gradient scaler owns this case (it skips the step and lowers its scale)."""
        if str(self.config.trainer.precision).startswith("16"):
            return
        grads = [p.grad.detach() for p in self.model.parameters() if p.grad is not None]
        if not grads:
            return
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g.float()) for g in grads]))
        # a forward can leave non-finite BatchNorm statistics behind a finite loss (outputs the
        # loss masks out, e.g. flow outside GMO): the same policy as a non-finite gradient
        statistics_finite = all(bool(torch.isfinite(b).all()) for b in self._norm_buffers() if b.is_floating_point())
        if bool(torch.isfinite(norm)) and statistics_finite:
            return
        if self.config.trainer.nonfinite == "stop":
            raise NonFiniteLossError(
                f"non-finite {'gradient norm' if statistics_finite else 'BatchNorm statistics'} ({float(norm)}) "
                f"at training step {self.global_step} "
                f"(epoch {self.current_epoch}) on batch sequences {getattr(self, '_sequence_ids', '?')}; "
                "set trainer.nonfinite=skip to skip such steps"
            )
        for parameter in self.model.parameters():
            parameter.grad = None  # AdamW leaves parameters without gradient untouched
        self._restore_norm_buffers()
        self.skipped_batches += 1
        self.log("train/skipped_batches", float(self.skipped_batches), rank_zero_only=True)

    # ----------------------------------------------------------------------- validation
    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        from cam4docc.models import decision_logits

        outputs = self.model(batch)
        losses = self.loss(outputs, batch)
        self.log("val/total", losses["total"].detach(), batch_size=len(batch["sequence_id"]), sync_dist=True)
        scores = decision_logits(outputs["occupancy_logits"], self.config.model)  # the forecast's decision rule
        predicted = scores.argmax(dim=2).to(torch.uint8).cpu().numpy()
        labels = batch["labels"].to(torch.uint8).cpu().numpy()
        for sample in range(predicted.shape[0]):
            gt = io.SparseFrames.from_dense(labels[sample], "label", background=io.FREE)
            pred = io.SparseFrames.from_dense(predicted[sample], "label", background=io.FREE)
            self.val_iou.update(gt, pred)

    def on_validation_epoch_end(self) -> None:
        result = self.val_iou.compute()
        self.val_iou.reset()
        for metric in ("IoU_c", "IoU_f", "wIoU_f"):
            for name, value in (result.get(metric) or {}).items():
                if value is not None and np.isfinite(value):
                    self.log(f"val/{metric}_{name}", float(value), rank_zero_only=True)

    # ----------------------------------------------------------------------- optimisation
    def configure_optimizers(self):
        optim = self.config.optim
        backbone, rest = [], []
        for name, parameter in self.model.named_parameters():
            if parameter.requires_grad:
                (backbone if name.startswith(optim.backbone_prefix) else rest).append(parameter)
        groups = [{"params": rest, "lr": optim.lr, "name": "model"}]
        if backbone:
            groups.append({"params": backbone, "lr": optim.lr * optim.backbone_lr_multiplier, "name": "backbone"})
        optimizer = torch.optim.AdamW(groups, lr=optim.lr, weight_decay=optim.weight_decay, betas=optim.betas)
        total = self.trainer.estimated_stepping_batches
        if not math.isfinite(total):
            total = optim.warmup_steps + 1
        total, warmup = int(total), optim.warmup_steps
        start, end = optim.warmup_start_ratio, optim.min_lr_ratio

        def factor(step: int) -> float:  # a function, so LambdaLR stores nothing unpicklable
            return cosine_with_warmup(step, warmup, total, start, end)

        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    # ----------------------------------------------------------------------- checkpoints
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # plain types only, so checkpoints load with torch.load(weights_only=True)
        checkpoint[CHECKPOINT_KEY] = {"config": to_dict(self.config), "skipped_batches": self.skipped_batches}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.skipped_batches = int(checkpoint.get(CHECKPOINT_KEY, {}).get("skipped_batches", 0))


def batch_norms(model: nn.Module) -> list[nn.Module]:
    """The BatchNorm layers of ``model`` that keep running statistics."""
    return [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.track_running_stats]


@torch.no_grad()  # statistics only: the forwards below build no autograd graph
def recompute_batch_norm_statistics(model: nn.Module, batches, forward: Callable[[Any], Any]) -> int:
    """"Precise BN": replace every BatchNorm's running mean / variance by their plain average
    over ``batches`` (forwarded in train mode with the current weights). Returns the number of
    batches used (0 when the new statistics were not finite and the old ones were kept). The
    running statistics that training leaves behind lag the weights (momentum 0.1 over changing
    weights), which with small batches and small data sets (one sequence, batch 1) makes
    eval-mode outputs differ badly from train-mode ones."""
    norms = batch_norms(model)
    if not norms:
        return 0
    momenta = [m.momentum for m in norms]
    was_training = model.training
    saved = [(m.running_mean.clone(), m.running_var.clone()) for m in norms]
    for norm in norms:
        norm.reset_running_stats()
        norm.momentum = None  # cumulative average over the batches below
    model.train()
    used = 0
    try:
        for batch in batches:
            forward(batch)
            used += 1
    finally:
        for norm, momentum in zip(norms, momenta):
            norm.momentum = momentum
        model.train(was_training)
    if not all(bool(torch.isfinite(m.running_mean).all() and torch.isfinite(m.running_var).all()) for m in norms):
        # a non-finite forward (bf16 overflow) must not poison the statistics: keep the old ones
        for norm, (mean, var) in zip(norms, saved):
            norm.running_mean.copy_(mean)
            norm.running_var.copy_(var)
        return 0
    return used


class PreciseBatchNorm(L.Callback):
    """At the end of every training epoch (before its checkpoint is written), recompute the
    BatchNorm statistics over ``num_batches`` training batches (``trainer.precise_bn_batches``)."""

    def __init__(self, num_batches: int):
        self.num_batches = num_batches

    def on_train_epoch_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        from lightning.fabric.utilities.apply_func import move_data_to_device

        loader = trainer.train_dataloader
        batches = (b for _, b in zip(range(self.num_batches), loader))

        def forward(batch):
            with trainer.precision_plugin.forward_context():
                module.model(move_data_to_device(batch, module.device))

        recompute_batch_norm_statistics(module.model, batches, forward)


class OccupancyDataModule(L.LightningDataModule):
    """Train / val loaders over a built root (``data.train_split`` / ``data.val_split``)."""

    def __init__(self, config: ExperimentConfig, root: str | os.PathLike):
        super().__init__()
        self.config, self.root = config, Path(root)
        self._resumed = False

    def state_dict(self) -> dict[str, Any]:
        return {"epoch_shuffle_seed": self.config.trainer.seed}  # not empty: Lightning hands it back on resume

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._resumed = True  # the first training epoch may start mid-way

    def dataset(self, split: str, train: bool) -> OccupancyDataset:
        return OccupancyDataset(
            self.root, split, self.config.task, self.config.input_spec(), self.config.data, train=train
        )

    def has_split(self, split: str) -> bool:
        return bool(io.list_sequences(self.root, split)) if (self.root / split).is_dir() else False

    def train_dataloader(self):
        from cam4docc.engine.preempt import ignore_stop_signals
        from cam4docc.engine.resume import EpochShuffle, SeededItems, batches_done

        dataset = SeededItems(self.dataset(self.config.data.train_split, train=True), self.config.trainer.seed)
        # the order of each epoch follows (seed, epoch); an epoch resumed mid-way skips its trained batches
        order = EpochShuffle(len(dataset), self.config.data.batch_size, self.config.trainer.seed,
                             lambda: self.trainer.current_epoch if self.trainer else 0,
                             (lambda: batches_done(self.trainer)) if self._resumed else None)
        # the workers outlive a stop signal sent to the whole job: the batch under way arrives (engine/preempt.py)
        return make_loader(dataset, self.config.data, shuffle=True, sampler=order, worker_init_fn=ignore_stop_signals)

    def val_dataloader(self):
        from cam4docc.engine.preempt import ignore_stop_signals

        return make_loader(self.dataset(self.config.data.val_split, train=False), self.config.data, shuffle=False,
                           worker_init_fn=ignore_stop_signals)


def load_checkpoint(path: str | os.PathLike) -> tuple[ExperimentConfig, dict[str, torch.Tensor], dict[str, Any]]:
    """A training checkpoint -> (its ExperimentConfig, the model's state dict, the raw
    checkpoint). Loaded with ``weights_only=True``: nothing in it can run code."""
    from cam4docc.config import ConfigError
    from cam4docc.engine.config import from_mapping
    from cam4docc.models.weights_file import load_weights_file

    checkpoint = load_weights_file(path, "checkpoint")
    if CHECKPOINT_KEY not in checkpoint or "state_dict" not in checkpoint:
        raise ConfigError(f"{path}: not a cam4docc training checkpoint (no '{CHECKPOINT_KEY}' entry)")
    config = from_mapping(checkpoint[CHECKPOINT_KEY]["config"])
    state = {k[len("model."):]: v for k, v in checkpoint["state_dict"].items() if k.startswith("model.")}
    return config, state, checkpoint
