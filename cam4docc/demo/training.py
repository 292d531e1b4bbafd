"""The demo's training step: time each method, give every run the same number of optimiser
steps (``budget.equal_steps``), train and forecast the val split, and form OCFNet*."""

from __future__ import annotations

from pathlib import Path

from cam4docc.demo.budget import MIN_STEPS, SETUP_SECONDS, Clock, RunCost, equal_steps, time_training_step
from cam4docc.demo.config import PLAN_FRACTION, DemoConfig
from cam4docc.demo.methods import Method, PlannedRun, subset_size
from cam4docc.demo.record import DemoRecord, RunRecord


def slug(name: str) -> str:
    """A file name for a table row: ``OCFNet*`` -> ``ocfnet-star``."""
    import re

    return re.sub(r"[^a-z0-9]+", "-", name.lower().replace("*", " star")).strip("-")


def time_methods(config: DemoConfig, built: Path, runs: list[PlannedRun], record: DemoRecord) -> None:
    """Seconds per training step of each method (``record.step_seconds``), timed once per method:
    its tasks differ by one class only."""
    for run in runs:
        method = run.method
        if method.name not in record.step_seconds:
            first_stage = list(method.stages[0]) if method.stages else []
            overrides = [f"task={run.task}", *method.overrides, *first_stage]
            record.step_seconds[method.name] = round(time_training_step(method.preset, overrides, built,
                                                                        config.threads), 3)


def train_all(config: DemoConfig, built: Path, out: Path, runs: list[PlannedRun], forecast_s: float,
              reserve_s: float, clock: Clock, record: DemoRecord) -> None:
    """Train every run that fits for the same number of steps (``record.steps_per_run``), in
    priority order; the others are recorded as skipped. ``forecast_s``: seconds reserved for
    each run's forecast, ``reserve_s``: for everything after training."""
    costs = [RunCost(max(len(r.method.stages), 1), record.step_seconds[r.method.name], forecast_s) for r in runs]
    steps, fit = equal_steps(PLAN_FRACTION * clock.left() - reserve_s, costs)
    if config.max_steps is not None:  # smoke tests: every run, at most max_steps
        steps, fit = min(steps, config.max_steps) if steps else config.max_steps, len(runs)
    record.steps_per_run = steps
    clock.say(f"  every method trains {steps} optimiser steps"
              + (f"; {len(runs) - fit} run(s) do not fit" if fit < len(runs) else ""))
    planned_s, spent_s = 0.0, 0.0  # the finished runs' planned and measured training seconds
    for i, (planned, cost) in enumerate(zip(runs, costs)):
        method, task = planned.method, planned.task
        expected = cost.calls * SETUP_SECONDS + steps * cost.step_s
        if i >= fit and planned_s > 0:
            # a left-out run comes back if, at the pace the runs so far measured, it fits after all
            pace = spent_s / planned_s
            if pace * expected + cost.forecast_s <= PLAN_FRACTION * clock.left() - reserve_s:
                fit = i + 1
                clock.say(f"  {method.name}, task {task}: fits after all (the runs so far took {pace:.2f} x "
                          "their timed estimate)")
        if i >= fit:
            run = RunRecord(method.name, method.preset, task, status="skipped",
                            error=f"out of budget: with it, every method would train fewer than {MIN_STEPS} steps")
            clock.say(f"  {method.name}, task {task}: SKIPPED: {run.error}")
        else:
            # a time cap per run, so one slow run cannot eat the later runs' time
            later = sum(c.calls * SETUP_SECONDS + steps * c.step_s + c.forecast_s for c in costs[i + 1:fit])
            cap_s = min(2.0 * expected, clock.left() - reserve_s - later - cost.forecast_s)
            run = train_and_predict(config, built, out, method, task, steps, cap_s, clock)
            if run.train_s is not None:
                planned_s, spent_s = planned_s + expected, spent_s + run.train_s
        run.scored_tasks = list(planned.scored)
        if method.key == "ocfnet":
            run.train_sequences = subset_size(built)
        record.runs.append(run)


def _overrides(config: DemoConfig, method: Method, task: int, steps: int, minutes: float) -> list[str]:
    """The training overrides of one stage of a demo run."""
    return [f"task={task}", f"trainer.max_steps={steps}", f"trainer.max_minutes={minutes:.4f}",
            "trainer.limit_val_batches=0", f"data.workers={min(config.workers, 2)}",
            "data.cache=true",  # a few sequences, many epochs: decode images / targets once per worker
            "optim.warmup_steps=5",  # a run of tens of steps: a short warm-up, or most of it is warm-up
            *method.overrides]


def train_and_predict(config: DemoConfig, built: Path, out: Path, method: Method, task: int, steps: int,
                      cap_s: float, clock: Clock) -> RunRecord:
    """Train ``method`` on ``task`` for ``steps`` optimiser steps (split over its stages, each from
    the previous stage's checkpoint), stopping early at ``cap_s`` seconds of training, then
    forecast val. A failure is recorded (and printed), not raised: the other methods still run."""
    import torch

    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.predict import predict
    from cam4docc.engine.train import train

    stages = method.stages or ((),)
    stage_steps = max(1, steps // len(stages))
    stage_minutes = max(cap_s / len(stages) / 60.0, 0.05)
    run = RunRecord(method.name, method.preset, task, stages=len(method.stages),
                    planned_steps=stage_steps * len(stages), cap_minutes=round(stage_minutes * len(stages), 3))
    clock.say(f"  {method.name}, task {task}: training {run.planned_steps} steps"
              f"{f' in {len(stages)} stages' if method.stages else ''} ({method.preset}; "
              f"stops at {stage_minutes * len(stages):.1f} min)")
    base = _overrides(config, method, task, stage_steps, stage_minutes)
    try:
        checkpoint, done, train_s = None, [], 0.0
        for number, stage in enumerate(stages):
            folder = (
                out / "runs" / (f"{slug(method.name)}_task{task}" + (f"_stage{number + 1}" if method.stages else ""))
            )
            previous = [f"model.spc.init_from={checkpoint}"] if checkpoint else []
            trained = train(load_experiment(method.preset, base + list(stage) + previous), built, folder)
            checkpoint = trained["checkpoint"]
            done.append(trained["global_step"])
            train_s += trained["elapsed_s"]
            run.status, run.epochs = trained["status"], trained["epochs"]
        run.steps, run.train_s, run.checkpoint = sum(done), round(train_s, 2), checkpoint
        run.stage_steps = done if method.stages else None
        clock.say(f"  {method.name}, task {task}: {sum(done)} steps in {train_s:.0f} s; forecasting the val split")
        pred_dir = out / "pred" / slug(method.name) / f"task{task}"
        predicted = predict(checkpoint, str(built), str(pred_dir), split="val", workers=0, with_flow=method.flow,
                            device="cuda" if torch.cuda.is_available() else "cpu")
        run.predictions = str(pred_dir)
        run.predict_s_per_sequence = round(predicted["seconds_per_sequence"], 3)
    except Exception as error:  # noqa: BLE001 - one broken method must not hide the others' results
        run.status, run.error = "failed", f"{type(error).__name__}: {error}"
        clock.say(f"  {method.name}, task {task}: FAILED: {run.error}")
    return run


def ocfnet_star(built: Path, folder: Path, methods: list[Method], clock: Clock,
                record: DemoRecord) -> dict[str, dict[int, Path]]:
    """OCFNet* of task 1 from the OCFNet-dagger and PowerBEV-3D task-1 forecasts (the
    supplementary's instance-prediction baseline), written to ``folder``: {OCFNET_STAR: {1: folder}},
    or {} with the reason in ``record.not_run`` when either forecast is missing."""
    from cam4docc.demo.methods import OCFNET_STAR

    learned = record.forecasts()
    keys = {m.key: m.name for m in methods}
    if "ocfnet-dagger" not in keys and "powerbev3d" not in keys:
        return {}
    have = [keys.get(k) for k in ("ocfnet-dagger", "powerbev3d")]
    if not all(name and 1 in learned.get(name, {}) for name in have):
        record.not_run[OCFNET_STAR] = "needs the task-1 forecasts of both OCFNet-dagger and PowerBEV-3D"
        return {}
    from cam4docc.instances.ocfnet_star import combine_ocfnet_star

    clock.say("  OCFNet*: OCFNet-dagger occupancy + PowerBEV-3D flow on their shared GMO voxels (task 1)")
    try:
        combined = combine_ocfnet_star(learned[have[0]][1], learned[have[1]][1], folder, data_root=built,
                                       progress=False)
    except ValueError as error:
        record.not_run[OCFNET_STAR] = f"{type(error).__name__}: {error}"
        clock.say(f"  OCFNet*: FAILED: {error}")
        return {}
    record.seconds["ocfnet_star_s"] = combined["seconds"]
    record.ocfnet_star = {k: combined[k] for k in ("sequences", "gmo_voxels", "voxels_with_powerbev_flow")}
    return {OCFNET_STAR: {1: folder}}
