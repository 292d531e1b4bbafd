"""``run_demo``: the demo's steps in order, each a function that fills its part of the ``DemoRecord``."""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path

from cam4docc.demo.budget import Clock
from cam4docc.demo.config import EVAL_SECONDS_PER_SEQUENCE, FIGURE_SECONDS, OUTPUT_DIRS, OUTPUT_FILES, DemoConfig
from cam4docc.demo.methods import (
    BUILTIN_METHODS,
    NOT_DEFAULT,
    OCFNET_STAR,
    TABLE_ORDER,
    Method,
    learned_methods,
    planned_runs,
    training_tasks,
)
from cam4docc.demo.occ3d import run_occ3d
from cam4docc.demo.record import DemoRecord
from cam4docc.demo.report import demo_tables, report_markdown
from cam4docc.demo.threads import choose_threads
from cam4docc.demo.training import ocfnet_star, slug, time_methods, train_all
from cam4docc.demo.zoo_rows import instance_rows, summary_line, zoo_forecasts
from cam4docc.errors import UserError

Forecasts = dict[str, dict[int, Path]]  # table row -> task -> forecast folder


def reference_kinds() -> tuple[str, ...]:
    """The reference forecasters of the present ground truth (``engine.reference``), extra table rows."""
    from cam4docc.engine.reference import PRESENT_KINDS

    return PRESENT_KINDS


def prepare_out(out: Path, overwrite: bool) -> None:
    """An empty ``out``, or with ``overwrite`` one whose earlier demo outputs are removed."""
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


def synthesise(config: DemoConfig, out: Path, clock: Clock, record: DemoRecord):
    """1: the mini world in the nuScenes format; returns its ``SynthInfo``."""
    from cam4docc.synthetic import generate

    clock.say(f"1/6 synthesising a mini world ({config.scenes} scenes x {config.frames_per_scene} key frames)")
    started = time.monotonic()
    info = generate(out / "world", preset="mini", seed=config.seed, num_scenes=config.scenes, workers=config.workers,
                    frames_per_scene=config.frames_per_scene, image_size=tuple(config.image_size))
    record.seconds["synth_s"] = round(time.monotonic() - started, 2)
    record.world = {"version": info.version, "splits": info.splits}
    return info


def build_labels(config: DemoConfig, info, out: Path, clock: Clock, record: DemoRecord) -> Path:
    """2: the labels of all four tasks; returns the built root."""
    from cam4docc import io
    from cam4docc.builder.config import BuildConfig
    from cam4docc.builder.runner import run_build
    from cam4docc.config import GridConfig
    from cam4docc.sources import open_source

    clock.say("2/6 building the labels of all four tasks (GMO, fine GMO/GSO, instances, flow)")
    started = time.monotonic()
    built = out / "built"
    source = open_source("nuscenes", str(info.dataroot), info.version, str(info.occupancy_root), None)
    w, full = config.grid_half_width, GridConfig()  # the Cam4DOcc grid, cut to |x|, |y| < w
    grid = dataclasses.replace(full, lower=(-w, -w, full.lower[2]), upper=(w, w, full.upper[2]))
    summary = run_build(source, built, BuildConfig(grid=grid), workers=config.workers)
    record.seconds["build_s"] = round(time.monotonic() - started, 2)
    record.build = {k: summary[k] for k in ("sequences", "sequences_written", "instances", "seconds")}
    record.sequences = {split: len(io.list_sequences(built, split)) for split in ("train", "val")}
    if not all(record.sequences.values()):
        raise UserError(f"{built}: the world gave no train or no val sequences; use more --scenes / --frames")
    return built


def reference_forecasts(config: DemoConfig, built: Path, out: Path, has_fine: bool, clock: Clock,
                        record: DemoRecord) -> Forecasts:
    """3: the reference forecasts of the val split. One forecast of task 3 / 4 serves task 1 / 2
    too: it holds exactly the GMO voxels of the task-1 / 2 forecast (GMO wins over GSO)."""
    from cam4docc.engine.reference import predict_reference

    if not config.references:
        return {}
    clock.say(f"3/6 reference forecasts ({', '.join(reference_kinds())}) of the val split")
    started = time.monotonic()
    forecasts: Forecasts = {}
    for kind in reference_kinds():
        for task, scored in training_tasks(tuple(config.tasks), has_fine, per_task=False).items():
            folder = out / "pred" / kind / f"task{task}"
            predict_reference(built, folder, kind, task, split="val")
            for scored_task in scored:
                forecasts.setdefault(f"{kind} (reference)", {})[scored_task] = folder
    record.seconds["references_s"] = round(time.monotonic() - started, 2)
    return forecasts


def chosen_methods(config: DemoConfig, record: DemoRecord) -> list[Method]:
    """The learned methods of this run (``--method`` presets, else the built-ins by key); the
    built-ins left out by default are recorded with the reason."""
    if config.methods:
        return [Method(slug(name), name, preset, vpq=True) for name, preset in config.methods]
    record.not_run.update({m.name: NOT_DEFAULT[m.key] for m in BUILTIN_METHODS
                           if m.key not in config.method_keys and m.key in NOT_DEFAULT})
    return learned_methods(tuple(config.method_keys))


def evaluate_all(built: Path, out: Path, rows: Forecasts, with_vpq: set[str], record: DemoRecord) -> None:
    """5: every forecast of every row, VPQ on task 1 for the rows in ``with_vpq``."""
    from cam4docc.engine.evaluate import evaluate
    from cam4docc.io.atomic import atomic_write_json

    for name, per_task in rows.items():
        for task, folder in sorted(per_task.items()):
            result = evaluate(built, folder, task, vpq=(task == 1 and name in with_vpq), split="val", progress=False)
            record.results.setdefault(name, {})[task] = result
            atomic_write_json(out / "results" / f"{slug(name)}_task{task}.json", result)


def draw_figures(config: DemoConfig, built: Path, out: Path, val: list[str], forecasts: Forecasts,
                 has_fine: bool) -> dict[str, dict[str, str]]:
    """6: figures of up to ``config.figures`` evenly spaced val sequences: task 1 (with a GIF)
    and task 3, each beside the first learned method's forecast (else a reference's)."""
    from cam4docc.viz import VizConfig, render_sequence

    count = min(config.figures, len(val))
    chosen = [val[round(i * (len(val) - 1) / max(count - 1, 1))] for i in range(count)] if count else []
    learned = [name for name in forecasts if not name.endswith("(reference)")]
    figures: dict[str, dict[str, str]] = {}
    for task in [t for t in (1, 3) if t in config.tasks and (t == 1 or has_fine)]:
        forecaster = next((n for n in learned + list(forecasts) if task in forecasts[n]), None)
        for sequence_id in dict.fromkeys(chosen):
            files = render_sequence(
                built, sequence_id, out / "figures", pred_dir=forecasts[forecaster][task] if forecaster else None,
                config=VizConfig(task=task, gif=(task == 1)), pred_name=forecaster or "forecast",
            )
            figures[f"{sequence_id}_task{task}"] = {"forecaster": forecaster, "sequence": sequence_id,
                                                    "task": str(task), **files}
    return figures


def write_report_html(built: Path, out: Path, report: str, figures: dict[str, dict[str, str]],
                      rows: Forecasts) -> None:
    """``report.html`` beside report.md: the same text and tables, then the 4D viewer of the
    figured sequences beside every table row's forecast of their task."""
    from cam4docc.viz.html import write_report

    entries = []
    for files in figures.values():
        task = int(files["task"])
        entries.append((files["sequence"], task, {name: per[task] for name, per in rows.items() if task in per}))
    write_report(out / "report.html", report, built, entries, title="Cam4DOcc demo report")


def table_rows(record: DemoRecord, star: Forecasts, references: Forecasts, zoo: Forecasts | None = None) -> Forecasts:
    """The table rows: the learned methods in the paper's order, the zoo's, OCFNet*, then the references."""
    order = {name: i for i, name in enumerate(TABLE_ORDER)}
    rows = dict(sorted(record.forecasts().items(), key=lambda item: order.get(item[0], len(order))))
    return {**rows, **(zoo or {}), **star, **references}


def run_demo(config: DemoConfig, overwrite: bool = False) -> DemoRecord:
    """Run every step; returns (and writes to ``OUT/demo.json``) what was run and measured."""
    import torch

    from cam4docc import io
    from cam4docc.config import save_config, to_dict
    from cam4docc.io.atomic import atomic_write_json, atomic_write_text

    clock = Clock(config.minutes)
    out = Path(config.out)
    prepare_out(out, overwrite)
    save_config(config, out / "demo_config.yaml")
    record = DemoRecord(config=to_dict(config))
    threads, record.threads = (config.threads, {"threads": config.threads}) if config.threads else choose_threads()
    config = dataclasses.replace(config, threads=threads)
    torch.set_num_threads(threads)
    clock.say(f"torch threads: {threads}" + ("" if "probe_s" not in record.threads else
              f" (timed at the start: {record.threads['probe_s']} s per probe by thread count)"))
    built = build_labels(config, synthesise(config, out, clock, record), out, clock, record)
    has_fine, val = io.read_index(built).has_fine, io.list_sequences(built, "val")
    references = reference_forecasts(config, built, out, has_fine, clock, record)
    zoo = zoo_forecasts(config, built, out, has_fine, clock, record)
    occ3d_table = run_occ3d(config, out, clock, record)  # before the plan: training gets the time left after it

    methods = chosen_methods(config, record)
    runs = planned_runs(training_tasks(tuple(config.tasks), has_fine, config.train_per_task), methods)
    clock.say(f"4/6 timing training steps of each method; then {len(runs)} training run(s) of the same "
              "number of steps, each followed by its forecast of the val split")
    time_methods(config, built, runs, record)
    scored_forecasts = sum(len(run.scored) for run in runs) + len(references) + len(zoo) + 1  # + OCFNet*
    reserve_s = FIGURE_SECONDS * min(config.figures, len(val)) + EVAL_SECONDS_PER_SEQUENCE * scored_forecasts * len(val)
    train_all(config, built, out, runs, len(val) * config.predict_seconds_per_sequence, reserve_s, clock, record)
    star = ocfnet_star(built, out / "pred" / slug(OCFNET_STAR) / "task1", methods, clock, record)

    clock.say("5/6 evaluating every forecast (IoU_c, IoU_f, IoU~_f, per-horizon IoU; VPQ on task 1)")
    with_vpq = {m.name for m in methods if m.vpq} | set(star) | set(references) | instance_rows(record)
    rows = table_rows(record, star, references, zoo)
    evaluate_all(built, out, rows, with_vpq, record)
    clock.say(f"6/6 figures of {min(config.figures, len(val))} val sequence(s)")
    # the zoo's forecasts first: trained longest, they are the figures' learned forecasts when there
    record.figures = draw_figures(config, built, out, val, {**zoo, **record.forecasts(), **references}, has_fine)
    record.seconds["total_s"] = round(clock.elapsed(), 2)

    tables = demo_tables(record.results, instance_only=set(star))
    print("\n" + tables + "\n" + (occ3d_table + "\n" if occ3d_table else ""), flush=True)
    report = report_markdown(config, record, tables)
    atomic_write_text(out / "report.md", report)
    write_report_html(built, out, report, record.figures, rows)
    atomic_write_json(out / "demo.json", record.to_json())
    clock.say(summary_line(record, out / "report.md"))
    return record
