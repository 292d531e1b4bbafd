"""Pre-emption-safe training: a stop signal ends ``train`` at a step it resumes from exactly.

SLURM pre-empts a job (and ``scancel`` ends one) with SIGTERM, then SIGKILL after the
partition's grace time; ``sbatch --signal=USR1@120`` sends SIGUSR1 that long before the time
limit; Ctrl-C sends SIGINT. On the first of these (``STOP_SIGNALS``) training goes on to the
next point from which ``last.ckpt`` resumes exactly (``StopOnSignal``): the end of the optimizer
step under way, where it writes ``last.ckpt`` first; or, when the signal comes after an epoch's
last batch (in validation, at the epoch's end), right there: ``last.ckpt`` already holds that
step. ``train`` then writes ``result.json`` (status ``interrupted``) and ``cam4docc`` exits
128 + the signal (143, 130, 138). A second signal stops at once: the step under way is lost,
the previous ``last.ckpt`` stays whole (it is written atomically).

Lightning's own SIGTERM handler (it ends ``fit`` at the next batch with a SystemExit whose
status is 0, saving nothing) and its SLURM auto-requeue handler for SIGUSR1 are replaced while
training runs; requeueing is the job script's (docs/training.md). DataLoader workers ignore
the signals (``ignore_stop_signals``): a terminal's Ctrl-C and SLURM signal every process of
the job, and a worker that died of one would fail the batch under way.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Any

import lightning as L

from cam4docc.engine.resume import LastCheckpoint
from cam4docc.errors import Interrupted

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1)


class StopSignals:
    """While entered (a context manager), the first of ``STOP_SIGNALS`` only records its number
    in ``received``; a second raises ``Interrupted`` at once. Outside the main thread, where
    Python cannot take signals, it installs nothing."""

    def __init__(self):
        self.received: int | None = None
        self._previous: dict[int, Any] = {}
        self._pid = os.getpid()

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            self._previous = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}
            self.install()
        return self

    def __exit__(self, *exc_info: Any) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}

    def install(self) -> None:
        """Take the signals (again): Lightning sets its own SIGTERM handler when ``fit`` starts."""
        if self._previous:
            for signum in STOP_SIGNALS:
                signal.signal(signum, self._handle)

    def _handle(self, signum: int, frame: Any) -> None:
        if os.getpid() != self._pid:  # a forked DataLoader worker, before ignore_stop_signals ran in it
            return
        if self.received is None:
            self.received = signum
            print(f"cam4docc train: {signal.Signals(signum).name}: stopping after the step under way, with a "
                  "checkpoint (send it again to stop at once, without one)", file=sys.stderr, flush=True)
            return
        raise Interrupted(signum, f"stopped at once by a second {signal.Signals(signum).name}")


class StopOnSignal(L.pytorch.callbacks.Checkpoint):
    """Ends training (raises ``Interrupted``) at the first point after a stop signal from which
    ``last.ckpt`` resumes exactly: after an optimizer step, writing ``last.ckpt`` there unless
    ``last`` just did; in validation and at an epoch's end, when ``last.ckpt`` already holds the
    current step (it is written after every epoch's last batch). A Checkpoint, so that Lightning
    runs it after the other callbacks (which see the step's batch first) and after ``last``.
    Every process of a DDP run decides alike: a signal may reach them a step apart, or one only."""

    def __init__(self, signals: StopSignals, last: LastCheckpoint):
        self.signals, self.last = signals, last

    def _requested(self, trainer: L.Trainer) -> bool:
        return trainer.strategy.reduce_boolean_decision(self.signals.received is not None, all=False)

    def _stop(self) -> None:
        raise Interrupted(self.signals.received or signal.SIGTERM, "stopped by a signal")

    def on_train_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self.signals.install()  # Lightning registered its SIGTERM handler just before this hook

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        if self._requested(trainer) and self.last.after_step(trainer, batch_idx):
            if self.last.saved_step != trainer.global_step:
                self.last.save(trainer)
            self._stop()

    def _stop_if_saved(self, trainer: L.Trainer) -> None:
        if self._requested(trainer) and self.last.saved_step == trainer.global_step:
            self._stop()

    def on_validation_batch_end(self, trainer: L.Trainer, *args: Any) -> None:
        self._stop_if_saved(trainer)

    def on_train_epoch_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self._stop_if_saved(trainer)


def ignore_stop_signals(worker_id: int) -> None:
    """``worker_init_fn`` of the training loaders: a worker survives the stop signals that reach
    the whole job, so that the batch under way arrives; the main process ends the workers when
    it stops. SIGINT and SIGUSR1 are ignored; SIGTERM once (the job's), the next one ends the
    worker as usual (the loader's own terminate() of a worker that does not exit)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGUSR1, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _default_on_next_sigterm)


def _default_on_next_sigterm(signum: int, frame: Any) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
