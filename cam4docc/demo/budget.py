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
from pathlib import Path
from typing import Sequence

#: Seconds of a real training step per second of a timed synthetic one (measured on a 2-core
#: machine with the data cache on: OCFNet tiny 1.42 / 1.06 s, static world 0.48 / 0.31 s; other
#: runs on the same VM gave 0.65-1.3, so the demo re-admits left-out runs when the pace allows).
DATA_STEP_OVERHEAD = 1.4
#: Steps timed per method (after one warm-up step).
TIMED_STEPS = 3
#: Fewer steps than this is no training: runs are dropped instead. Measured on the demo world with
#: BatchNorm: the tiny 3-class OCFNet forecast no GMO at all after 46-80 steps, and GMO IoU_f
#: 7.4-8.8 after 111-131; with instance norm (the tiny preset now), task 1 from the task-3 model:
#: OCFNet 1.0 after 60 steps and 8.9 after 100, the static world 9.8 and 7.6 (it learns its one
#: frame sooner, so fewer steps would favour it).
MIN_STEPS = 100
#: Seconds a training call spends outside its steps, until measured (set-up, first epoch's reads,
#: last checkpoint; measured 5-15 s for the tiny presets on the demo world).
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
    # the mean of 3 steps after the warm-up: one step alone measured up to 2 x too slow
    measured = measure_train_step(config.model, threads=threads or None, steps=TIMED_STEPS)
    return measured["seconds_wall"] * DATA_STEP_OVERHEAD
