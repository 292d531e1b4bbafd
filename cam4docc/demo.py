"""``cam4docc demo [--out DIR] [--minutes M]``: the whole benchmark, end to end, on a synthetic world.

Synthesises a ``mini`` world (nuScenes format), builds the labels of all four tasks, writes
the reference forecasts (static-oracle, constant-velocity), trains every learned method
(OCFNet ``tiny`` and each baseline preset ``configs/baselines/*tiny*.yaml``) for its share of
the time budget, forecasts the val split, evaluates everything in one pass per task, prints
the paper's tables and writes ``DIR/report.md``, ``DIR/demo.json``, ``DIR/demo_config.yaml``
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

from cam4docc.cli import UserError

#: The learned methods trained by default: (table row, experiment preset). Baseline presets
#: named ``configs/baselines/*tiny*.yaml`` are added when they exist (see ``learned_methods``).
DEFAULT_LEARNED = (("OCFNet (tiny)", "tiny"),)
#: Baseline presets of the tiny (CPU) size whose names do not say so: (table row, preset).
#: The static world is the comparison the demo exists for (does forecasting beat copying
#: the present?), so it is always trained.
TINY_BASELINES = (("Static world (tiny)", "baselines/static_world"),)
#: Folders the demo writes inside DIR (``--overwrite`` removes exactly these).
OUTPUT_DIRS = ("world", "built", "pred", "runs", "results", "figures")
OUTPUT_FILES = ("report.md", "demo.json", "demo_config.yaml")
#: A learned forecast (network, sparse upsampling near occupied voxels, instances) costs about
#: as much as 2 reference forecasts of the same sequence; budget the first one at 3 x.
PREDICT_OVER_REFERENCE = 3.0
#: Seconds a training run spends outside its time limit (data set-up, model, checkpoint).
TRAIN_OVERHEAD_SECONDS = 45.0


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
    methods: tuple[tuple[str, str], ...] = ()  # (row, preset); empty: learned_methods()
    references: bool = True
    train_per_task: bool = False
    max_steps: int | None = None  # cap optimiser steps per training (smoke tests)
    figures: int = 3
    workers: int = 2
    grid_half_width: float = 51.2  # metres: the label grid is x, y in [-w, w), z in [-5, 3) at 0.2 m
    predict_seconds_per_sequence: float = 10.0  # budget reserved per forecast sequence (CPU), until measured


def learned_methods() -> list[tuple[str, str]]:
    """OCFNet (tiny), the static world (``TINY_BASELINES``) and every baseline preset
    ``configs/baselines/*tiny*.yaml`` that exists."""
    from cam4docc.config import PRESET_DIR

    methods = list(DEFAULT_LEARNED)
    methods += [(row, preset) for row, preset in TINY_BASELINES if (PRESET_DIR / f"{preset}.yaml").is_file()]
    for path in sorted((PRESET_DIR / "baselines").glob("*tiny*.yaml")):
        methods.append((path.stem, f"baselines/{path.stem}"))
    return methods


def reference_kinds() -> tuple[str, ...]:
    try:
        from cam4docc.engine.reference import KINDS
    except ImportError:  # the reference forecasters are optional
        return ()
    return tuple(KINDS)


def slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def training_tasks(tasks: tuple[int, ...], has_fine: bool, per_task: bool) -> dict[int, list[int]]:
    """training task -> the tasks its model is scored on. Shared: a 3-class model (task 3 / 4)
    also serves the GMO-only task of the same GMO labels (1 / 2)."""
    tasks = tuple(t for t in tasks if has_fine or t == 1)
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
    from cam4docc.build.config import BuildConfig
    from cam4docc.build.runner import run_build
    from cam4docc.build.sources import open_source
    from cam4docc.config import GridConfig, save_config, to_dict
    from cam4docc.engine.evaluate import evaluate
    from cam4docc.io.atomic import atomic_write_json, atomic_write_text
    from cam4docc.synthetic import generate

    clock = Clock(config.minutes)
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
    reference_per_sequence = 0.0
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
        forecasts = len(reference_kinds()) * len(reference_plan) * len(val)
        reference_per_sequence = record["steps"]["references_s"] / max(forecasts, 1)

    methods = list(config.methods) or learned_methods()
    runs = [(name, preset, task) for name, preset in methods for task in plan]
    say(clock, f"4/6 training {len(runs)} model(s) within the budget, then forecasting the val split")
    # Until a learned forecast has been timed, budget one like PREDICT_OVER_REFERENCE reference
    # forecasts (measured on a 2-core machine), or the configured guess if that is more.
    guess = max(config.predict_seconds_per_sequence, PREDICT_OVER_REFERENCE * reference_per_sequence)
    measured: list[float] = []
    for i, (name, preset, task) in enumerate(runs):
        run = train_and_predict(config, clock, built, out, name, preset, task, len(val), len(runs) - i, measured, guess)
        run["scored_tasks"] = plan[task]
        record["runs"].append(run)
        if run["status"] != "failed":
            for scored in plan[task]:
                predictions.setdefault(name, {})[scored] = Path(run["predictions"])

    say(clock, "5/6 evaluating every forecast (IoU_c, IoU_f, IoU~_f, per-horizon IoU; VPQ on task 1)")
    # Table rows: the learned methods first, the reference forecasters as extra rows below.
    predictions = dict(sorted(predictions.items(), key=lambda item: item[0].endswith("(reference)")))
    for name, per_task in predictions.items():
        for task, folder in sorted(per_task.items()):
            result = evaluate(built, folder, task, vpq=(task == 1), split="val", progress=False)
            record["results"].setdefault(name, {})[task] = result
            atomic_write_json(out / "results" / f"{slug(name)}_task{task}.json", result)

    say(clock, f"6/6 figures of {min(config.figures, len(val))} val sequence(s)")
    record["figures"] = draw_figures(config, built, out, val, predictions, index.has_fine)
    record["steps"]["total_s"] = round(clock.elapsed(), 2)

    from cam4docc.viz.tables import all_tables

    tables = all_tables(record["results"])
    print("\n" + tables + "\n", flush=True)
    atomic_write_text(out / "report.md", report_markdown(config, record, tables))
    atomic_write_json(out / "demo.json", record)
    say(clock, f"done: {out / 'report.md'}")
    return record


def train_and_predict(config: DemoConfig, clock: Clock, built: Path, out: Path, name: str, preset: str, task: int,
                      num_val: int, runs_left: int, measured: list[float], guess: float) -> dict[str, Any]:
    """Train ``preset`` on ``task`` for this run's share of what is left, then forecast val.
    ``measured``: seconds per sequence of the forecasts so far (appended to); ``guess``: the
    seconds per sequence to budget before any was measured. A failure is
    recorded (and printed), not raised: the other methods still run."""
    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.predict import predict
    from cam4docc.engine.train import train

    # Forecasting costs what the slowest forecast so far cost (or the configured guess) per sequence.
    per_sequence = max(measured) if measured else guess
    reserve = num_val * per_sequence * runs_left + 20.0 * config.figures
    share_minutes = max(((clock.left() - reserve) / runs_left - TRAIN_OVERHEAD_SECONDS) / 60.0, 0.05)
    folder = out / "runs" / f"{slug(name)}_task{task}"
    run: dict[str, Any] = {"method": name, "preset": preset, "task": task, "train_minutes": round(share_minutes, 3)}
    overrides = [f"task={task}", f"trainer.max_minutes={share_minutes:.4f}", "trainer.limit_val_batches=0",
                 f"data.workers={min(config.workers, 2)}",
                 # a few sequences, many epochs: decode images / targets once per worker
                 "data.cache=true",
                 # a time-bounded run of tens of steps: a short warm-up, or most of it is warm-up
                 "optim.warmup_steps=5"]
    if config.max_steps is not None:
        overrides.append(f"trainer.max_steps={config.max_steps}")
    say(clock, f"  {name}, task {task}: training for up to {share_minutes:.1f} min ({preset})")
    try:
        experiment = load_experiment(preset, overrides)
        trained = train(experiment, built, folder)
        run.update(status=trained["status"], steps=trained["global_step"], epochs=trained["epochs"],
                   train_s=trained["elapsed_s"], checkpoint=trained["checkpoint"])
        say(clock, f"  {name}, task {task}: {trained['global_step']} steps; forecasting {num_val} val sequences")
        import torch

        predicted = predict(trained["checkpoint"], str(built), str(out / "pred" / slug(name) / f"task{task}"),
                            split="val", workers=0, device="cuda" if torch.cuda.is_available() else "cpu")
        run.update(predictions=str(out / "pred" / slug(name) / f"task{task}"),
                   predict_s_per_sequence=round(predicted["seconds_per_sequence"], 3))
        measured.append(predicted["seconds_per_sequence"])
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
        "| method | trained on task | status | steps | train s | predict s / seq |",
        "|---|--:|---|--:|--:|--:|",
    ]
    for run in record["runs"]:
        lines.append(f"| {run['method']} | {run['task']} | {run['status']} | {run.get('steps', '--')} | "
                     f"{run.get('train_s', '--')} | {run.get('predict_s_per_sequence', '--')} |")
        if run["status"] == "failed":
            lines.append(f"|  | | {run['error'][:200]} | | | |")
    shared = sorted({(run["task"], scored) for run in record["runs"] if run["status"] != "failed"
                     for scored in run.get("scored_tasks", []) if scored != run["task"]})
    if shared:
        lines += ["", "Scored on another task's model (its GMO output; GSO counts as rest): "
                  + ", ".join(f"task {scored} from the task-{task} model" for task, scored in shared) + "."]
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
def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = DemoConfig()
    parser.add_argument("--out", default=d.out, help=f"output folder (default: ./{d.out})")
    parser.add_argument("--minutes", type=float, default=d.minutes, help=f"wall-clock budget (default {d.minutes:g})")
    parser.add_argument("--scenes", type=int, default=d.scenes, help=f"synthetic scenes (default {d.scenes}; 20%% val)")
    parser.add_argument("--frames", type=int, default=d.frames_per_scene,
                        help=f"key frames per scene (default {d.frames_per_scene}; a sequence needs 7)")
    parser.add_argument("--image-size", type=int, nargs=2, default=list(d.image_size), metavar=("H", "W"))
    parser.add_argument("--tasks", type=int, nargs="+", default=list(d.tasks), choices=(1, 2, 3, 4))
    parser.add_argument("--method", action="append", default=[], metavar="NAME=PRESET",
                        help="a learned method to train (repeatable; default: OCFNet tiny + baselines/*tiny*)")
    parser.add_argument("--no-reference", action="store_true", help="skip the static-oracle / constant-velocity rows")
    parser.add_argument("--train-per-task", action="store_true", help="one model per task (default: per GMO label kind)")
    parser.add_argument("--max-steps", type=int, default=None, help="cap optimiser steps per training")
    parser.add_argument("--figures", type=int, default=d.figures, help=f"sequences to draw (default {d.figures})")
    parser.add_argument("--workers", type=int, default=d.workers, help=f"processes (default {d.workers})")
    parser.add_argument("--seed", type=int, default=d.seed)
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
    if args.minutes <= 0 or args.scenes < 2 or args.frames < 7 or args.workers < 1 or args.figures < 0:
        raise UserError("need --minutes > 0, --scenes >= 2 (train and val), --frames >= 7, --workers >= 1, --figures >= 0")
    config = DemoConfig(
        out=args.out, minutes=args.minutes, seed=args.seed, scenes=args.scenes, frames_per_scene=args.frames,
        image_size=tuple(args.image_size), tasks=tuple(sorted(set(args.tasks))), methods=tuple(methods),
        references=not args.no_reference, train_per_task=args.train_per_task, max_steps=args.max_steps,
        figures=args.figures, workers=args.workers, grid_half_width=args.grid_half_width,
    )
    run_demo(config, overwrite=args.overwrite)
    return 0
