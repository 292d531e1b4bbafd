"""What one ``cam4docc demo`` run did and measured: a typed record, written as ``DIR/demo.json``."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

#: Run states without a forecast to score.
UNSCORED_STATES = ("planned", "failed", "skipped")


@dataclasses.dataclass
class RunRecord:
    """One training run of a learned method on ``task`` and its forecast of the val split;
    ``scored_tasks``: the tasks that forecast is scored on. Seconds are wall-clock."""

    method: str
    preset: str
    task: int
    scored_tasks: list[int] = dataclasses.field(default_factory=list)
    status: str = "planned"  # then a Lightning status (finished, time_limit, ...), failed or skipped
    stages: int = 0
    planned_steps: int = 0
    cap_minutes: float = 0.0
    steps: int | None = None
    stage_steps: list[int] | None = None
    epochs: int | None = None
    train_s: float | None = None
    checkpoint: str | None = None
    predictions: str | None = None  # the forecast folder
    predict_s_per_sequence: float | None = None
    train_sequences: int | None = None  # for a subset method: how many it trained on
    error: str | None = None

    @property
    def scored(self) -> bool:
        return self.status not in UNSCORED_STATES


@dataclasses.dataclass
class DemoRecord:
    """Everything the report is written from. ``results[row][task]``: an ``evaluate`` result;
    ``seconds``: wall seconds of each step (``synth_s``, ``build_s``, ..., ``total_s``)."""

    config: dict[str, Any]
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)
    world: dict[str, Any] = dataclasses.field(default_factory=dict)
    build: dict[str, Any] = dataclasses.field(default_factory=dict)
    sequences: dict[str, int] = dataclasses.field(default_factory=dict)
    step_seconds: dict[str, float] = dataclasses.field(default_factory=dict)  # method -> s per training step
    steps_per_run: int = 0
    runs: list[RunRecord] = dataclasses.field(default_factory=list)
    not_run: dict[str, str] = dataclasses.field(default_factory=dict)  # row -> why
    ocfnet_star: dict[str, int] | None = None
    results: dict[str, dict[int, dict[str, Any]]] = dataclasses.field(default_factory=dict)
    figures: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)
    zoo: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)  # zoo row -> entry, provenance
    threads: dict[str, Any] = dataclasses.field(default_factory=dict)  # the torch threads chosen, and why
    occ3d: dict[str, Any] = dataclasses.field(default_factory=dict)  # the Occ3D section (demo.occ3d.run_occ3d)

    def forecasts(self) -> dict[str, dict[int, Path]]:
        """row -> task -> forecast folder of the scored training runs."""
        folders: dict[str, dict[int, Path]] = {}
        for run in self.runs:
            if run.scored and run.predictions:
                for task in run.scored_tasks:
                    folders.setdefault(run.method, {})[task] = Path(run.predictions)
        return folders

    def to_json(self) -> dict[str, Any]:
        """A JSON-able dict; a run's unset fields are left out."""
        data = dataclasses.asdict(self)
        data["runs"] = [{k: v for k, v in run.items() if v is not None} for run in data["runs"]]
        return data
