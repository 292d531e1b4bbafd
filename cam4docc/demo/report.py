"""The demo's tables and ``DIR/report.md``, written from its ``DemoRecord``.

The report is a list of sections (``SECTIONS``), each a function of the record that returns
Markdown lines; a new section is one more function there.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from cam4docc.demo.config import DemoConfig
from cam4docc.demo.occ3d import occ3d_section
from cam4docc.demo.record import DemoRecord
from cam4docc.demo.zoo_rows import zoo_section
from cam4docc.viz.tables import UNDEFINED, markdown


def demo_tables(results: dict[str, dict[int, Any]], instance_only: set[str]) -> str:
    """The paper's tables: tasks 1-4 and the per-horizon table without the ``instance_only``
    rows (OCFNet*: OCFNet-dagger's occupancy, so the same IoUs), then the VPQ table with them."""
    from cam4docc.viz.tables import horizon_table, task_table, vpq_table

    occupancy = {name: per_task for name, per_task in results.items() if name not in instance_only}
    tasks = sorted({task for per_task in occupancy.values() for task in per_task})
    parts = [task_table(occupancy, task) for task in tasks]
    parts.append(horizon_table(occupancy, tuple(tasks)))
    vpq_tasks = sorted({t for per_task in results.values() for t, r in per_task.items() if "VPQ" in r})
    parts += [vpq_table(results, t) for t in vpq_tasks]
    return "\n\n".join(parts)


def _summary(config: DemoConfig, record: DemoRecord, tables: str) -> list[str]:
    return [
        "# Cam4DOcc demo report",
        "",
        "Everything below was measured by this run of `cam4docc demo` on a synthetic world "
        "(procedurally generated, not recorded by a vehicle). The learned models trained for minutes on a CPU, "
        "far from the paper's 8 x A100 schedule, so their numbers say that the pipeline works, not how good the "
        "method is. Reference forecasters read the ground truth of the present frame (oracles, not camera methods).",
        "",
        f"- world: {config.scenes} scenes x {config.frames_per_scene} key frames, images {config.image_size[1]} x "
        f"{config.image_size[0]}; {record.sequences['train']} train / {record.sequences['val']} val sequences",
        f"- build: {record.build['sequences_written']} sequences, {record.build['instances']} instances, "
        f"{record.build['seconds']:.1f} s",
        f"- total: {record.seconds['total_s'] / 60:.1f} min (budget {config.minutes:g} min)",
    ]


def _training_runs(config: DemoConfig, record: DemoRecord, tables: str) -> list[str]:
    lines = [
        "## Training runs",
        "",
        f"Every learned method trains the same number of optimiser steps, {record.steps_per_run} here, as "
        "the paper trains every method on one schedule: as many as the budget allows, from training steps timed "
        "per method before training (estimated s per step, data loading included: "
        + ", ".join(f"{name} {seconds:.2f}" for name, seconds in record.step_seconds.items())
        + "). A run that reaches its time cap first stops early (status time_limit); a failed or skipped "
        "run's reason is in the notes.",
        "",
    ]
    header = ["method", "trained on task", "status", "steps", "train s", "predict s / seq"]
    rows = [[run.method, str(run.task), run.status] + [UNDEFINED if v is None else str(v) for v in
                                                       (run.steps, run.train_s, run.predict_s_per_sequence)]
            for run in record.runs]
    lines.append(markdown(header, rows))
    shared = sorted({(run.task, scored) for run in record.runs if run.scored
                     for scored in run.scored_tasks if scored != run.task})
    if shared:
        lines += ["", "Scored on another task's model (its GMO output; GSO counts as rest): "
                  + ", ".join(f"task {scored} from the task-{task} model" for task, scored in shared) + "."]
    return lines


def _notes(config: DemoConfig, record: DemoRecord, tables: str) -> list[str]:
    notes = []
    subset = [run for run in record.runs if run.train_sequences is not None]
    if subset:
        notes.append(f"OCFNet (1/6 data) trained on a uniform 1/6 subset of the training sequences: "
                     f"{subset[0].train_sequences} of {record.sequences['train']} (on a tiny world a "
                     "handful), OCFNet-dagger on all of them, as in the paper.")
    if record.ocfnet_star:
        star = record.ocfnet_star
        notes.append(f"OCFNet* = OCFNet-dagger occupancy with PowerBEV-3D's flow on the GMO voxels both forecast "
                     f"({star['voxels_with_powerbev_flow']} of {star['gmo_voxels']} GMO voxels over "
                     f"{star['sequences']} sequences), OCFNet-dagger's own elsewhere; its IoUs are OCFNet-dagger's, "
                     "so it is a row of the instance table only.")
    notes += [f"Not run: {name}: {reason}." for name, reason in record.not_run.items()]
    notes += [f"Not scored: {run.method}, task {run.task}: {run.status} ({run.error})."
              for run in record.runs if run.status in ("failed", "skipped")]
    return ["## Notes", ""] + [f"- {note}" for note in notes] if notes else []


def _results(config: DemoConfig, record: DemoRecord, tables: str) -> list[str]:
    return ["## Results (val split, %)", "", tables]


def _figures(config: DemoConfig, record: DemoRecord, tables: str) -> list[str]:
    out = Path(config.out)
    lines = ["## Figures", ""]
    for key, files in record.figures.items():
        lines += [f"### {key} (forecast: {files['forecaster']})", "",
                  f"![{key}]({Path(files['figure']).relative_to(out)})"]
        if "gif" in files:
            lines.append(f"\nAnimation: [{Path(files['gif']).name}]({Path(files['gif']).relative_to(out)})")
        lines.append("")
    return lines + ["Raw results: `results/*.json` (one per method and task), `demo.json` (everything)."]


#: The report's sections in order: (config, record, tables) -> Markdown lines ([] = left out).
SECTIONS: list[Callable[[DemoConfig, DemoRecord, str], list[str]]] = [
    _summary, _training_runs, zoo_section, _notes, _results, occ3d_section, _figures,
]


def report_markdown(config: DemoConfig, record: DemoRecord, tables: str) -> str:
    """``DIR/report.md``: every section of ``SECTIONS`` that has something to say."""
    sections = [section(config, record, tables) for section in SECTIONS]
    return "\n\n".join("\n".join(lines) for lines in sections if lines) + "\n"
