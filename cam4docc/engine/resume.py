"""Exact resume and checkpoint retention.

Exact resume: every epoch's training order is a function of (seed, epoch) alone
(``EpochShuffle``), and an epoch resumed from a checkpoint written inside it skips the batches
that checkpoint had already trained on (Lightning restores its loop counters; the sampler reads
them). With the model, optimizer, schedule and loop state in the checkpoint, a run killed at
any step and resumed from its last checkpoint gives the same losses at every later step as a
run that went through (CPU, ``trainer.deterministic``; docs/training.md): each item's augmentation
is drawn from a generator seeded by (seed, epoch, item) (``SeededItems``).

Retention (``checkpoint_callbacks``): ``last.ckpt`` (every ``every_n_steps`` optimizer steps and
after every epoch's last batch) plus the ``keep`` best epoch checkpoints by validation loss (the newest ones
without validation).
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator

import lightning as L
import numpy as np
import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from cam4docc.io.atomic import atomic_path

# Lightning warns on every mid-epoch resume that the order cannot be restored: EpochShuffle restores it
warnings.filterwarnings("ignore", message="You're resuming from a checkpoint that ended before the epoch ended")


class EpochShuffle(torch.utils.data.Sampler[int]):
    """A random permutation of ``range(size)`` seeded by ``seed + epoch()``, the trainer's epoch
    when an iteration starts (not Lightning's ``set_epoch`` count, which runs one ahead when a
    run resumes from an epoch-end checkpoint). ``batches_done``: in a resumed run, how many
    batches of the current epoch the checkpoint had trained (read by the first iteration only,
    which skips their ``batches_done() x batch_size`` indices); None: a fresh run."""

    def __init__(self, size: int, batch_size: int, seed: int, epoch: Callable[[], int],
                 batches_done: Callable[[], int] | None = None):
        self.size, self.batch_size, self.seed = size, batch_size, seed
        self.epoch, self.batches_done = epoch, batches_done

    def __len__(self) -> int:
        return self.size  # the whole epoch: Lightning counts the batches of an epoch from it

    def __iter__(self) -> Iterator[int]:
        epoch = self.epoch()
        order = torch.randperm(self.size, generator=torch.Generator().manual_seed(self.seed + epoch))
        skip = self.batches_done() * self.batch_size if self.batches_done else 0
        self.batches_done = None  # later iterations (the next epochs, precise BN's) start at the beginning
        yield from (epoch * self.size + order[skip:]).tolist()  # the epoch travels with the index: SeededItems


class SeededItems(torch.utils.data.Dataset):
    """``dataset`` read through ``EpochShuffle``'s indices ``epoch x size + i``: item i, drawn with
    torch's generator seeded by (seed, epoch, i), so that its augmentation is a function of those
    alone, in any worker process and after any resume (the caller's generator is left as it was)."""

    def __init__(self, dataset: torch.utils.data.Dataset, seed: int):
        self.dataset, self.seed = dataset, seed

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item: int) -> Any:
        epoch, index = divmod(int(item), len(self.dataset))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(np.random.SeedSequence([self.seed, epoch, index]).generate_state(1)[0]))
            return self.dataset[index]


def batches_done(trainer: L.Trainer | None) -> int:
    """Batches of the current training epoch already trained when its iteration starts: 0 in
    a fresh epoch, the checkpoint's count in an epoch resumed mid-way; 0 when the epoch is
    complete (a checkpoint of its end: the next iteration is precise BN's or the next epoch's).
    One process only: under DDP Lightning's distributed sampler re-splits the order, and the
    epoch restarts."""
    if trainer is None or trainer.world_size > 1:
        return 0
    done = int(trainer.fit_loop.epoch_loop.batch_progress.current.ready)
    return done if done < trainer.num_training_batches else 0


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoints written to a temporary name beside them and then renamed: a run killed while it
    saves keeps its previous ``last.ckpt`` whole. Serialised in memory first (as Lightning does),
    then written once, straight into that file: a full disk then raises the file's OSError
    (torch.save to a file turns it into an "unexpected pos" RuntimeError, and Lightning's writer
    goes through a temporary file in /tmp, whose name the error gives)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any = None) -> None:
        buffer = io.BytesIO()
        torch.save(checkpoint, buffer)
        with atomic_path(path) as tmp:
            tmp.write_bytes(buffer.getbuffer())


class LastCheckpoint(L.pytorch.callbacks.Checkpoint):
    """``last.ckpt``, overwritten every ``every_n_steps`` optimizer steps (0: never mid-epoch) and
    after the last batch of every epoch. Lightning resumes exactly from a checkpoint written
    after a batch (it runs the rest: validation, precise BN, the epoch end), but not from one
    written at an epoch end without validation (it trains one batch too many), so none is
    written there; and ModelCheckpoint writes its last file only when it also keeps a best one."""

    def __init__(self, path: str | Path, every_n_steps: int):
        self.path, self.every_n_steps = Path(path), every_n_steps
        self.saved_step: int | None = None  # the global step of the last.ckpt this run wrote last

    @staticmethod
    def after_step(trainer: L.Trainer, batch_idx: int) -> bool:
        """True at a batch's end where a checkpoint resumes exactly: after an optimizer step (with
        gradient accumulation, only its last micro-batch: the others' gradients are in no file)
        or after the epoch's last batch."""
        stepped = (batch_idx + 1) % trainer.accumulate_grad_batches == 0
        return stepped or batch_idx + 1 == trainer.num_training_batches

    def save(self, trainer: L.Trainer) -> None:
        trainer.save_checkpoint(self.path, weights_only=False)  # the full state: it resumes a run
        self.saved_step = trainer.global_step

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        # global_step moves once per optimizer step
        every = self.every_n_steps and trainer.global_step % self.every_n_steps == 0
        if (self.after_step(trainer, batch_idx) and every) or batch_idx + 1 == trainer.num_training_batches:
            self.save(trainer)


def checkpoint_callbacks(checkpoint_dir: str | Path, keep: int, every_n_steps: int, monitor: str | None,
                         ) -> list[L.Callback]:
    """``last.ckpt`` (``LastCheckpoint``) and ``epochNNN.ckpt`` for the ``keep`` best epochs by
    ``monitor`` (lowest; None: the newest epochs; -1 keeps every epoch, 0 none)."""
    best = L.pytorch.callbacks.ModelCheckpoint(
        dirpath=checkpoint_dir, filename="epoch{epoch:03d}", auto_insert_metric_name=False, monitor=monitor,
        mode="min", save_top_k=keep if monitor or keep <= 0 else 1, save_on_train_epoch_end=monitor is None)
    return [best, LastCheckpoint(Path(checkpoint_dir) / "last.ckpt", every_n_steps)]


def check_resume_checkpoint(path: str | Path, module: L.LightningModule, task: int) -> None:
    """ConfigError naming ``path`` unless it is a readable cam4docc checkpoint of ``task`` whose
    tensors fit ``module`` (a truncated file or another task's would fail deep inside Lightning)."""
    from cam4docc.config import ConfigError
    from cam4docc.engine.module import load_checkpoint

    saved, _, raw = load_checkpoint(path)
    if saved.task != task:
        raise ConfigError(f"--resume {path}: a checkpoint of task {saved.task}, this run trains task {task}")
    expected = {name: tuple(value.shape) for name, value in module.state_dict().items()}
    stored = {name: tuple(value.shape) for name, value in raw["state_dict"].items()}
    for name in sorted(set(expected) | set(stored)):
        if expected.get(name) != stored.get(name):
            raise ConfigError(f"--resume {path}: its {name} has shape {stored.get(name)}, this run's model "
                              f"{expected.get(name)} (resume with the config it was trained with)")
