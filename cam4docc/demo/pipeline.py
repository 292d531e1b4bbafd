"""``cam4docc demo [--out DIR] [--minutes M]``: the whole benchmark, end to end, on a synthetic world.

Synthesises a ``mini`` world (nuScenes format), builds the labels of all four tasks, writes
the reference forecasts (static-oracle, constant-velocity), trains the learned methods
(``BUILTIN_METHODS``: OCFNet-dagger on all training sequences, the static world, PowerBEV-3D on
the GMO tasks; OCFNet on a uniform 1/6 and SPC with ``--methods``) for the same number of
optimiser steps, as many as the time budget allows (``cam4docc.demo_budget``), forecasts the val
split, forms OCFNet* from the OCFNet-dagger and PowerBEV-3D forecasts, evaluates everything in one pass per task, prints the paper's tables (tasks 1-4,
per horizon, 3D instance prediction) and writes ``DIR/report.md``, ``DIR/demo.json``, ``DIR/demo_config.yaml``
and figures of a few sequences (``DIR/figures/``). Every number comes from this run.

To fit the budget, one model is trained per kind of GMO label by default: the task-3 model
(inflated GMO + GSO) is also scored on task 1, the task-4 model on task 2 (their GMO output is
exactly a task-1 / task-2 forecast; GSO counts as "rest"). ``--train-per-task`` trains one
model per task, as the paper does.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import shutil
import time
from pathlib import Path
from typing import Any

from cam4docc.errors import UserError
from cam4docc.tasks import TASKS
from cam4docc.demo_budget import MIN_STEPS, SETUP_SECONDS, RunCost, equal_steps, time_training_step
from cam4docc.demo_methods import (BUILTIN_METHODS, DEFAULT_METHOD_KEYS, NOT_DEFAULT, OCFNET_STAR, TABLE_ORDER,
                                   Method, demo_tables, learned_methods, ocfnet_star, subset_size)


#: Folders the demo writes inside DIR (``--overwrite`` removes exactly these).
OUTPUT_DIRS = ("world", "built", "pred", "runs", "results", "figures")
OUTPUT_FILES = ("report.md", "demo.json", "demo_config.yaml")
#: Seconds reserved per drawn figure sequence (task 1 with a GIF, task 3).
FIGURE_SECONDS = 12.0
#: Share of the time left that the training plan may fill (the rest absorbs estimation errors).
PLAN_FRACTION = 0.92
#: Seconds reserved per scored forecast and val sequence (reading the files, IoU, VPQ).
EVAL_SECONDS_PER_SEQUENCE = 0.5


@dataclasses.dataclass
class DemoConfig:
    """What the demo runs. ``minutes`` bounds the whole run; training gets what is left."""

    out: str = "demo"
    minutes: float = 15.0
    seed: int = 0
    scenes: int = 4
    frames_per_scene: int = 10
    image_size: tuple[int, int] = (90, 160)
    tasks: tuple[int, ...] = (1, 2, 3, 4)
    method_keys: tuple[str, ...] = DEFAULT_METHOD_KEYS  # built-in methods (Method.key) to train
    methods: tuple[tuple[str, str], ...] = ()  # (row, preset) to train instead of method_keys
    references: bool = True
    train_per_task: bool = False
    max_steps: int | None = None  # cap optimiser steps per training (smoke tests)
    figures: int = 3
    workers: int = 2
    grid_half_width: float = 51.2  # metres: the label grid is x, y in [-w, w), z in [-5, 3) at 0.2 m
    # torch intra-op threads of this process; 0: torch's default (one per core). With the data
    # cache the loader workers idle after the first epoch, so the cores go to the model: 50 tiny
    # OCFNet steps took 54 s at 2 threads vs 80 s at 1 on a quiet 2-core machine. On a machine
    # shared with other jobs, 1 avoids oversubscription (OpenMP barriers then cost 10 x).
    threads: int = 0
    # seconds reserved per forecast val sequence (a tiny model's forecast: 1.2-3.5 s on 2 cores)
    predict_seconds_per_sequence: float = 3.0


def reference_kinds() -> tuple[str, ...]:
    try:
        from cam4docc.engine.reference import KINDS
    except ImportError:  # the reference forecasters are optional
        return ()
    return tuple(KINDS)


def slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower().replace("*", " star")).strip("-")


def training_tasks(tasks: tuple[int, ...], has_fine: bool, per_task: bool) -> dict[int, list[int]]:
    """training task -> the tasks its model is scored on. Shared: a 3-class model (task 3 / 4)
    also serves the GMO-only task of the same GMO labels (1 / 2)."""
    tasks = tuple(t for t in tasks if has_fine or not TASKS[t].fine)
    if per_task:
        return {t: [t] for t in tasks}
    plan: dict[int, list[int]] = {}
    for gmo_only, with_gso in ((1, 3), (2, 4)):
        group = [t for t in (gmo_only, with_gso) if t in tasks]
        if group:
            plan[max(group)] = group
    return plan


class Clock:
    """Wall-clock budget of the run."""

    def __init__(self, minutes: float):
        self.start, self.total = time.monotonic(), minutes * 60.0

    def elapsed(self) -> float:
        return time.monotonic() - self.start

    def left(self) -> float:
        return self.total - self.elapsed()


def say(clock: Clock, message: str) -> None:
    print(f"[demo {clock.elapsed() / 60:5.1f} min] {message}", flush=True)


def prepare_out(out: Path, overwrite: bool) -> None:
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise UserError(f"--out {out}: not empty (pass --overwrite to replace an earlier demo there)")
        for name in OUTPUT_DIRS:
            if (out / name).is_dir():
                shutil.rmtree(out / name)
        for name in OUTPUT_FILES:
            if (out / name).is_file():
                (out / name).unlink()
    out.mkdir(parents=True, exist_ok=True)


def run_demo(config: DemoConfig, overwrite: bool = False) -> dict[str, Any]:
    """Run every step; returns (and writes to ``OUT/demo.json``) what was run and measured."""
    from cam4docc import io
    from cam4docc.builder.config import BuildConfig
    from cam4docc.builder.runner import run_build
    from cam4docc.builder.sources import open_source
    from cam4docc.config import GridConfig, save_config, to_dict
    from cam4docc.engine.evaluate import evaluate
    from cam4docc.io.atomic import atomic_write_json, atomic_write_text
    from cam4docc.synthetic import generate

    clock = Clock(config.minutes)
    if config.threads > 0:
        import torch

        torch.set_num_threads(config.threads)
    out = Path(config.out)
    prepare_out(out, overwrite)
    save_config(config, out / "demo_config.yaml")
    record: dict[str, Any] = {"config": to_dict(config), "steps": {}, "runs": [], "results": {}, "figures": {}}

    say(clock, f"1/6 synthesising a mini world ({config.scenes} scenes x {config.frames_per_scene} key frames)")
    started = time.monotonic()
    info = generate(out / "world", preset="mini", seed=config.seed, num_scenes=config.scenes, workers=config.workers,
                    frames_per_scene=config.frames_per_scene, image_size=tuple(config.image_size))
    record["steps"]["synth_s"] = round(time.monotonic() - started, 2)
    record["world"] = {"version": info.version, "splits": info.splits}

    say(clock, "2/6 building the labels of all four tasks (GMO, fine GMO/GSO, instances, flow)")
    started = time.monotonic()
    built = out / "built"
    source = open_source("nuscenes", str(info.dataroot), info.version, str(info.occupancy_root), None)
    w = config.grid_half_width
    build_config = BuildConfig(grid=GridConfig((-w, -w, -5.0), (w, w, 3.0), 0.2))
    summary = run_build(source, built, build_config, workers=config.workers)
    record["steps"]["build_s"] = round(time.monotonic() - started, 2)
    record["build"] = {k: summary[k] for k in ("sequences", "sequences_written", "instances", "seconds")}
    index = io.read_index(built)
    val = io.list_sequences(built, "val")
    if not val or not io.list_sequences(built, "train"):
        raise UserError(f"{built}: the world gave no train or no val sequences; use more --scenes / --frames")
    record["sequences"] = {"train": len(io.list_sequences(built, "train")), "val": len(val)}
    plan = training_tasks(tuple(config.tasks), index.has_fine, config.train_per_task)
    # A reference forecast of task 3 / 4 holds exactly the GMO voxels of its task 1 / 2
    # forecast (GMO wins over GSO), so one forecast serves both tasks.
    reference_plan = training_tasks(tuple(config.tasks), index.has_fine, per_task=False)

    predictions: dict[str, dict[int, Path]] = {}  # row -> task -> prediction folder
    if config.references:
        say(clock, f"3/6 reference forecasts ({', '.join(reference_kinds()) or 'none available'}) of the val split")
        from cam4docc.engine.reference import predict_reference

        started = time.monotonic()
        for kind in reference_kinds():
            for task, scored in reference_plan.items():
                folder = out / "pred" / kind / f"task{task}"
                predict_reference(built, folder, kind, task, split="val")
                for scored_task in scored:
                    predictions.setdefault(f"{kind} (reference)", {})[scored_task] = folder
        record["steps"]["references_s"] = round(time.monotonic() - started, 2)

    methods = [Method(slug(name), name, preset, vpq=True) for name, preset in config.methods] \
        or learned_methods(tuple(config.method_keys))
    record["not_run"] = {m.name: NOT_DEFAULT[m.key] for m in BUILTIN_METHODS
                         if not config.methods and m.key not in config.method_keys and m.key in NOT_DEFAULT}
    # PowerBEV-3D forecasts GMO only: it trains on the GMO-only task of each label kind.
    runs = []  # priority order: the first label kind's runs (tasks 1 / 3) first, methods in order
    for task, scored in plan.items():
        for method in methods:
            if not method.gmo_only:
                runs.append((method, task, scored))
            elif gmo_tasks := [t for t in scored if TASKS[t].gmo_only]:
                runs.append((method, gmo_tasks[0], gmo_tasks[:1]))
    say(clock, f"4/6 timing training steps of each method; then {len(runs)} training run(s) of the same "
               "number of steps, each followed by its forecast of the val split")
    record["step_seconds"] = {}
    for method, task, _ in runs:
        if method.name not in record["step_seconds"]:  # the tasks of one method differ by one class only
            first_stage = list(method.stages[0]) if method.stages else []
            record["step_seconds"][method.name] = round(time_training_step(
                method.preset, [f"task={task}", *method.overrides, *first_stage], built, config.threads), 3)
    forecast_s = len(val) * config.predict_seconds_per_sequence
    costs = [RunCost(max(len(m.stages), 1), record["step_seconds"][m.name], forecast_s) for m, _, _ in runs]
    scored_forecasts = sum(len(scored) for _, _, scored in runs) + len(predictions) + 1  # + OCFNet*
    reserve = FIGURE_SECONDS * min(config.figures, len(val)) + EVAL_SECONDS_PER_SEQUENCE * scored_forecasts * len(val)
    # plan on PLAN_FRACTION of what is left: the timed steps are estimates (the fine-label runs
    # measured up to 1.4 x slower per step than their timing)
    steps, fit = equal_steps(PLAN_FRACTION * clock.left() - reserve, costs)
    if config.max_steps is not None:  # smoke tests: every run, at most max_steps
        steps, fit = min(steps, config.max_steps) if steps else config.max_steps, len(runs)
    record["steps_per_run"] = steps
    say(clock, f"  every method trains {steps} optimiser steps" + (f"; {len(runs) - fit} run(s) do not fit" if fit < len(runs) else ""))
    learned: dict[str, dict[int, Path]] = {}
    planned_s, spent_s = 0.0, 0.0  # the finished runs' planned and measured training seconds
    for i, (method, task, scored) in enumerate(runs):
        expected = costs[i].calls * SETUP_SECONDS + steps * costs[i].step_s
        if i >= fit and planned_s > 0:
            # the runs so far were faster (or slower) than timed: a left-out run comes back if,
            # at the measured pace, it fits in what is left
            pace = spent_s / planned_s
            if pace * expected + costs[i].forecast_s <= PLAN_FRACTION * clock.left() - reserve:
                fit = i + 1
                say(clock, f"  {method.name}, task {task}: fits after all (the runs so far took {pace:.2f} x "
                           "their timed estimate)")
        if i >= fit:
            run = {"method": method.name, "preset": method.preset, "task": task, "status": "skipped",
                   "error": f"out of budget: with it, every method would train fewer than {MIN_STEPS} steps"}
            say(clock, f"  {method.name}, task {task}: SKIPPED: {run['error']}")
        else:
            # a time cap per run, so one slow run cannot eat the later runs' time
            later = sum(c.calls * SETUP_SECONDS + steps * c.step_s + c.forecast_s for c in costs[i + 1:fit])
            cap_s = min(2.0 * expected, clock.left() - reserve - later - costs[i].forecast_s)
            run = train_and_predict(config, built, out, method, task, steps, cap_s, clock)
            if "train_s" in run:
                planned_s, spent_s = planned_s + expected, spent_s + run["train_s"]
        run["scored_tasks"] = scored
        if method.key == "ocfnet":
            run["train_sequences"] = subset_size(built)
        record["runs"].append(run)
        if run["status"] not in ("failed", "skipped"):
            for scored_task in scored:
                learned.setdefault(method.name, {})[scored_task] = Path(run["predictions"])

    star = ocfnet_star(built, out / "pred" / slug(OCFNET_STAR) / "task1", learned, methods, record,
                       log=lambda message: say(clock, message))
    say(clock, "5/6 evaluating every forecast (IoU_c, IoU_f, IoU~_f, per-horizon IoU; VPQ on task 1)")
    # Table rows: the learned methods in the paper's order, OCFNet* (instance table only), then
    # the reference forecasters as extra rows.
    order = {name: i for i, name in enumerate(TABLE_ORDER)}
    rows = dict(sorted(learned.items(), key=lambda item: order.get(item[0], len(order))))
    rows.update(star)
    rows.update(predictions)
    with_vpq = {m.name for m in methods if m.vpq} | set(star) | set(predictions)
    for name, per_task in rows.items():
        for task, folder in sorted(per_task.items()):
            result = evaluate(built, folder, task, vpq=(task == 1 and name in with_vpq), split="val", progress=False)
            record["results"].setdefault(name, {})[task] = result
            atomic_write_json(out / "results" / f"{slug(name)}_task{task}.json", result)
    predictions = {**learned, **predictions}  # figures: the first trained method's forecast

    say(clock, f"6/6 figures of {min(config.figures, len(val))} val sequence(s)")
    record["figures"] = draw_figures(config, built, out, val, predictions, index.has_fine)
    record["steps"]["total_s"] = round(clock.elapsed(), 2)

    tables = demo_tables(record["results"], instance_only=set(star))
    print("\n" + tables + "\n", flush=True)
    atomic_write_text(out / "report.md", report_markdown(config, record, tables))
    atomic_write_json(out / "demo.json", record)
    say(clock, f"done: {out / 'report.md'}")
    return record


def train_and_predict(config: DemoConfig, built: Path, out: Path, method: Method, task: int, steps: int,
                      cap_s: float, clock: Clock) -> dict[str, Any]:
    """Train ``method`` on ``task`` for ``steps`` optimiser steps (split over its stages, each from
    the previous stage's checkpoint), stopping early at ``cap_s`` seconds of training, then
    forecast val. A failure is recorded (and printed), not raised: the other methods still run."""
    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.predict import predict
    from cam4docc.engine.train import train

    stages = method.stages or ((),)
    name = method.name
    stage_steps = max(1, steps // len(stages))
    stage_minutes = max(cap_s / len(stages) / 60.0, 0.05)
    run: dict[str, Any] = {"method": name, "preset": method.preset, "task": task, "stages": len(method.stages),
                           "planned_steps": stage_steps * len(stages), "cap_minutes": round(stage_minutes * len(stages), 3)}
    base = [f"task={task}", f"trainer.max_steps={stage_steps}", f"trainer.max_minutes={stage_minutes:.4f}",
            "trainer.limit_val_batches=0", f"data.workers={min(config.workers, 2)}",
            # a few sequences, many epochs: decode images / targets once per worker
            "data.cache=true",
            # a run of tens of steps: a short warm-up, or most of it is warm-up
            "optim.warmup_steps=5", *method.overrides]
    say(clock, f"  {name}, task {task}: training {stage_steps * len(stages)} steps"
               f"{f' in {len(stages)} stages' if method.stages else ''} ({method.preset}; "
               f"stops at {stage_minutes * len(stages):.1f} min)")
    pred_dir = out / "pred" / slug(name) / f"task{task}"
    try:
        checkpoint, done, train_s = None, [], 0.0
        for number, stage in enumerate(stages):
            folder = out / "runs" / (f"{slug(name)}_task{task}" + (f"_stage{number + 1}" if method.stages else ""))
            previous = [f"model.spc.init_from={checkpoint}"] if checkpoint else []
            trained = train(load_experiment(method.preset, base + list(stage) + previous), built, folder)
            checkpoint = trained["checkpoint"]
            done.append(trained["global_step"])
            train_s += trained["elapsed_s"]
            run.update(status=trained["status"], epochs=trained["epochs"])
        run.update(steps=sum(done), train_s=round(train_s, 2), checkpoint=checkpoint)
        if method.stages:
            run["stage_steps"] = done
        say(clock, f"  {name}, task {task}: {sum(done)} steps in {train_s:.0f} s; forecasting the val split")
        import torch

        predicted = predict(checkpoint, str(built), str(pred_dir), split="val", workers=0, with_flow=method.flow,
                            device="cuda" if torch.cuda.is_available() else "cpu")
        run.update(predictions=str(pred_dir), predict_s_per_sequence=round(predicted["seconds_per_sequence"], 3))
    except Exception as error:  # noqa: BLE001 - one broken method must not hide the others' results
        run.update(status="failed", error=f"{type(error).__name__}: {error}")
        say(clock, f"  {name}, task {task}: FAILED: {run['error']}")
    return run


def draw_figures(config: DemoConfig, built: Path, out: Path, val: list[str], predictions: dict[str, dict[int, Path]],
                 has_fine: bool) -> dict[str, dict[str, str]]:
    """Figures of up to ``config.figures`` evenly spaced val sequences: task 1 (with a GIF)
    and task 3, each beside the first learned method's forecast (else a reference's)."""
    from cam4docc.viz import VizConfig, render_sequence

    count = min(config.figures, len(val))
    chosen = [val[round(i * (len(val) - 1) / max(count - 1, 1))] for i in range(count)] if count else []
    learned = [name for name in predictions if not name.endswith("(reference)")]
    figures: dict[str, dict[str, str]] = {}
    for task in [t for t in (1, 3) if t in config.tasks and (t == 1 or has_fine)]:
        forecaster = next((n for n in learned + list(predictions) if task in predictions[n]), None)
        for sequence_id in dict.fromkeys(chosen):
            files = render_sequence(
                built, sequence_id, out / "figures", pred_dir=predictions[forecaster][task] if forecaster else None,
                config=VizConfig(task=task, gif=(task == 1)), pred_name=forecaster or "forecast",
            )
            figures[f"{sequence_id}_task{task}"] = {"forecaster": forecaster, **files}
    return figures


def report_markdown(config: DemoConfig, record: dict[str, Any], tables: str) -> str:
    out = Path(config.out)
    lines = [
        "# Cam4DOcc demo report",
        "",
        "Everything below was measured by this run of `cam4docc demo` on a synthetic world "
        "(procedurally generated, not recorded by a vehicle). The learned models trained for minutes on a CPU, "
        "far from the paper's 8 x A100 schedule, so their numbers say that the pipeline works, not how good the "
        "method is. Reference forecasters read the ground truth of the present frame (oracles, not camera methods).",
        "",
        f"- world: {config.scenes} scenes x {config.frames_per_scene} key frames, images {config.image_size[1]} x "
        f"{config.image_size[0]}; {record['sequences']['train']} train / {record['sequences']['val']} val sequences",
        f"- build: {record['build']['sequences_written']} sequences, {record['build']['instances']} instances, "
        f"{record['build']['seconds']:.1f} s",
        f"- total: {record['steps']['total_s'] / 60:.1f} min (budget {config.minutes:g} min)",
        "",
        "## Training runs",
        "",
        f"Every learned method trains the same number of optimiser steps, {record.get('steps_per_run', 0)} here, as "
        "the paper trains every method on one schedule: as many as the budget allows, from training steps timed "
        "per method before training (estimated s per step, data loading included: "
        + ", ".join(f"{name} {seconds:.2f}" for name, seconds in record.get("step_seconds", {}).items())
        + "). A run that reaches its time cap first stops early (status time_limit).",
        "",
        "| method | trained on task | status | steps | train s | predict s / seq |",
        "|---|--:|---|--:|--:|--:|",
    ]
    for run in record["runs"]:
        lines.append(f"| {run['method']} | {run['task']} | {run['status']} | {run.get('steps', '--')} | "
                     f"{run.get('train_s', '--')} | {run.get('predict_s_per_sequence', '--')} |")
        if run["status"] == "failed":  # a skipped run's reason is in the notes
            lines.append(f"|  | | {run['error'][:200]} | | | |")
    shared = sorted({(run["task"], scored) for run in record["runs"] if run["status"] not in ("failed", "skipped")
                     for scored in run.get("scored_tasks", []) if scored != run["task"]})
    if shared:
        lines += ["", "Scored on another task's model (its GMO output; GSO counts as rest): "
                  + ", ".join(f"task {scored} from the task-{task} model" for task, scored in shared) + "."]
    notes = []
    subset = [run for run in record["runs"] if "train_sequences" in run]
    if subset:
        notes.append(f"OCFNet (1/6 data) trained on a uniform 1/6 subset of the training sequences: "
                     f"{subset[0]['train_sequences']} of {record['sequences']['train']} (on a tiny world a "
                     "handful), OCFNet-dagger on all of them, as in the paper.")
    if "ocfnet_star" in record:
        star = record["ocfnet_star"]
        notes.append(f"OCFNet* = OCFNet-dagger occupancy with PowerBEV-3D's flow on the GMO voxels both forecast "
                     f"({star['voxels_with_powerbev_flow']} of {star['gmo_voxels']} GMO voxels over "
                     f"{star['sequences']} sequences), OCFNet-dagger's own elsewhere; its IoUs are OCFNet-dagger's, "
                     "so it is a row of the instance table only.")
    notes += [f"Not run: {name}: {reason}." for name, reason in record.get("not_run", {}).items()]
    notes += [f"Not scored: {run['method']}, task {run['task']}: {run['status']} ({run['error']})."
              for run in record["runs"] if run["status"] in ("failed", "skipped")]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {note}" for note in notes]
    lines += ["", "## Results (val split, %)", "", tables, "", "## Figures", ""]
    for key, files in record["figures"].items():
        lines.append(f"### {key} (forecast: {files['forecaster']})")
        lines.append("")
        lines.append(f"![{key}]({Path(files['figure']).relative_to(out)})")
        if "gif" in files:
            lines.append(f"\nAnimation: [{Path(files['gif']).name}]({Path(files['gif']).relative_to(out)})")
        lines.append("")
    lines += ["Raw results: `results/*.json` (one per method and task), `demo.json` (everything)."]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- command line
EXAMPLE = "cam4docc demo --out demo --minutes 15"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = DemoConfig()
    parser.add_argument("--out", default=d.out, help=f"output folder (default: ./{d.out})")
    parser.add_argument("--minutes", type=float, default=d.minutes, help=f"wall-clock budget (default {d.minutes:g})")
    parser.add_argument("--scenes", type=int, default=d.scenes, help=f"synthetic scenes (default {d.scenes}; 20%% val)")
    parser.add_argument("--frames", type=int, default=d.frames_per_scene,
                        help=f"key frames per scene (default {d.frames_per_scene}; a sequence needs 7)")
    parser.add_argument("--image-size", type=int, nargs=2, default=list(d.image_size), metavar=("H", "W"))
    parser.add_argument("--tasks", type=int, nargs="+", default=list(d.tasks), choices=(1, 2, 3, 4))
    parser.add_argument("--methods", nargs="+", default=list(d.method_keys), metavar="KEY",
                        choices=[m.key for m in BUILTIN_METHODS],
                        help=f"built-in methods to train (default: {' '.join(d.method_keys)}; also: spc)")
    parser.add_argument("--method", action="append", default=[], metavar="NAME=PRESET",
                        help="train this preset instead of the built-in methods (repeatable)")
    parser.add_argument("--no-reference", action="store_true", help="skip the static-oracle / constant-velocity rows")
    parser.add_argument("--train-per-task", action="store_true", help="one model per task (default: per GMO label kind)")
    parser.add_argument("--max-steps", type=int, default=None, help="cap optimiser steps per training")
    parser.add_argument("--figures", type=int, default=d.figures, help=f"sequences to draw (default {d.figures})")
    parser.add_argument("--workers", type=int, default=d.workers, help=f"processes (default {d.workers})")
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--threads", type=int, default=d.threads,
                        help="torch threads of the main process (default 0: torch's default, one per core; 1 on a shared machine)")
    parser.add_argument("--grid-half-width", type=float, default=d.grid_half_width, metavar="M",
                        help=f"label grid x, y in [-M, M) metres (default {d.grid_half_width}; smaller is faster)")
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier demo in --out")


def run(args: argparse.Namespace) -> int:
    methods = []
    for item in args.method:
        name, sep, preset = item.partition("=")
        if not sep or not name.strip() or not preset.strip():
            raise UserError(f"--method {item!r}: expected NAME=PRESET, e.g. 'OCFNet (tiny)=tiny'")
        methods.append((name.strip(), preset.strip()))
    if args.minutes <= 0 or args.scenes < 2 or args.frames < 7 or args.workers < 1 or args.figures < 0 or args.threads < 0:
        raise UserError("need --minutes > 0, --scenes >= 2 (train and val), --frames >= 7, --workers >= 1, --figures >= 0, --threads >= 0")
    config = DemoConfig(
        out=args.out, minutes=args.minutes, seed=args.seed, scenes=args.scenes, frames_per_scene=args.frames,
        image_size=tuple(args.image_size), tasks=tuple(sorted(set(args.tasks))), methods=tuple(methods),
        method_keys=tuple(dict.fromkeys(args.methods)),
        references=not args.no_reference, train_per_task=args.train_per_task, max_steps=args.max_steps,
        figures=args.figures, workers=args.workers, grid_half_width=args.grid_half_width, threads=args.threads,
    )
    run_demo(config, overwrite=args.overwrite)
    return 0
