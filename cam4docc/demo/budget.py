"""How ``cam4docc demo`` spends its time on training: the same number of steps for every method.

The paper trains every method on one schedule, so the demo does too: every learned method
trains the same number S of optimiser steps, S as large as the budget allows. A method's cost
per step is timed before training (the mean of ``TIMED_STEPS`` real training steps on a random
batch of the model's shapes, ``engine.profile.measure_train_step``), times ``DATA_STEP_OVERHEAD``
for the data loading and bookkeeping of a real run. Giving each method the same *time* instead
would hand the cheapest model (the static world: one frame, one stream) three times OCFNet's
steps.

Each run also pays a set-up (model, data loader, the first read of its sequences, the last
checkpoint) and its forecast of the val split. When S would fall below ``MIN_STEPS``, the
last runs in priority order are left out (and reported) until the rest fit.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Sequence

# Measured on the demo world (docs/demo.md, "The budget's constants").
#: Seconds of a real training step per second of a timed synthetic one (data loading, bookkeeping).
DATA_STEP_OVERHEAD = 1.4
#: Steps timed per method (after one warm-up step).
TIMED_STEPS = 3
#: Fewer steps than this is no training (the tiny OCFNet forecasts no GMO yet): runs are dropped instead.
MIN_STEPS = 100
#: Seconds a training call spends outside its steps (set-up, first epoch's reads, last checkpoint).
SETUP_SECONDS = 15.0


@dataclasses.dataclass(frozen=True)
class RunCost:
    """One planned training run: ``calls`` training calls (stages), ``step_s`` seconds per
    optimiser step, ``forecast_s`` seconds for its forecast of the val split."""

    calls: int
    step_s: float
    forecast_s: float


def equal_steps(seconds: float, runs: Sequence[RunCost], setup_s: float = SETUP_SECONDS,
                min_steps: int = MIN_STEPS) -> tuple[int, int]:
    """(S, n): the most optimiser steps S that each of the leading ``n`` runs (priority order)
    can train within ``seconds`` together, each paying its set-ups and forecast; the trailing
    runs are left out while S would be below ``min_steps``. (0, 0) when not even one run fits."""
    for count in range(len(runs), 0, -1):
        chosen = runs[:count]
        fixed = sum(run.calls * setup_s + run.forecast_s for run in chosen)
        per_step = sum(run.step_s for run in chosen)
        steps = int((seconds - fixed) / per_step) if per_step > 0 else 0
        if steps >= min_steps:
            return steps, count
    return 0, 0


def time_training_step(preset: str, overrides: Sequence[str], built: Path, threads: int) -> float:
    """Wall seconds of a training step of ``preset`` (with ``overrides``; the mean of
    ``TIMED_STEPS``) on a random batch at the built root's grid, times ``DATA_STEP_OVERHEAD``:
    what a step of a real run costs."""
    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.profile import measure_train_step
    from cam4docc.engine.train import adopt_built_grid

    config = adopt_built_grid(load_experiment(preset, list(overrides)), built)
    # the mean of several steps after the warm-up: one step alone is noisy
    measured = measure_train_step(config.model, threads=threads or None, steps=TIMED_STEPS)
    return measured["seconds_wall"] * DATA_STEP_OVERHEAD


class Clock:
    """Wall-clock budget of the run, and its log lines."""

    def __init__(self, minutes: float):
        self.start, self.total = time.monotonic(), minutes * 60.0

    def elapsed(self) -> float:
        return time.monotonic() - self.start

    def left(self) -> float:
        return self.total - self.elapsed()

    def say(self, message: str) -> None:
        print(f"[demo {self.elapsed() / 60:5.1f} min] {message}", flush=True)
