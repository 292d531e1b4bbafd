"""The model zoo's rows of ``cam4docc demo``: every shipped zoo entry (``cam4docc.zoo``) forecasts
the freshly synthesised val split beside the methods trained in this run, as "<method> (zoo)".

An entry was trained by one documented command (its provenance) on a world of another seed, so
the demo's world is new to it unless the seeds are equal (the report says so when they are).
The rows are there whatever the training budget allows: a run too short (or too loaded) to
train any method here still shows learned forecasts.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cam4docc.demo.budget import Clock
from cam4docc.demo.config import DemoConfig
from cam4docc.demo.record import DemoRecord
from cam4docc.errors import UserError

#: Marks a table row as the zoo's (the rows without it were trained in this run).
ZOO_SUFFIX = " (zoo)"
#: The tasks a model of each training task is scored on: a 3-class model (task 3 / 4) also serves
#: the GMO-only task of the same labels (1 / 2), as the demo's own models do.
SCORED_TASKS = {1: (1,), 2: (2,), 3: (1, 3), 4: (2, 4)}


def zoo_row(method: str) -> str:
    return f"{method}{ZOO_SUFFIX}"


def zoo_forecasts(config: DemoConfig, built: Path, out: Path, has_fine: bool, clock: Clock,
                  record: DemoRecord) -> dict[str, dict[int, Path]]:
    """Forecast the val split with every zoo entry whose tasks this run scores; returns
    {row: {task: forecast folder}} and fills ``record.zoo`` ({row: entry, provenance, seconds,
    or why it was not run})."""
    import torch

    from cam4docc import zoo
    from cam4docc.engine.predict import predict

    try:
        entries = zoo.list_entries()
    except zoo.ZooError as error:
        record.not_run["model zoo"] = str(error)
        return {}
    forecasts: dict[str, dict[int, Path]] = {}
    for entry in entries:
        row = zoo_row(entry.method)
        tasks = [t for t in SCORED_TASKS.get(entry.task, ()) if t in config.tasks and (t == 1 or has_fine)]
        if not tasks:
            continue
        world = entry.provenance.get("world", {})
        record.zoo[row] = {"entry": entry.name, "task": entry.task, "command": entry.provenance.get("command"),
                           "commit": entry.provenance.get("commit"), "world_seed": world.get("seed"),
                           "world_scenes": world.get("scenes"), "steps": entry.provenance.get("steps"),
                           "minutes": entry.provenance.get("minutes"),
                           # the decision rule it forecasts with (cam4docc.models.decision) and its choice
                           "logit_adjustment": entry.provenance["config"]["model"].get("logit_adjustment", 0.0),
                           "decision_command": entry.provenance.get("decision", {}).get("command")}
        record.zoo[row]["flow"] = flow = bool(entry.provenance.get("flow", True))  # flow: instances, VPQ
        clock.say(f"  {row}: forecasting the val split ({entry.name}, {entry.provenance.get('steps')} steps)")
        folder = out / "pred" / "zoo" / entry.name
        try:
            checkpoint = zoo.as_checkpoint(entry, out / "runs" / "zoo" / f"{entry.name}.ckpt")
            predicted = predict(str(checkpoint), str(built), str(folder), split="val", workers=0, with_flow=flow,
                                device="cuda" if torch.cuda.is_available() else "cpu")
        except (ValueError, UserError) as error:  # a zoo grid other than the demo's (--grid-half-width), a stale entry
            record.zoo[row]["error"] = f"{type(error).__name__}: {error}"  # the report's zoo section says it
            clock.say(f"  {row}: not run: {error}")
            continue
        record.zoo[row]["predict_s_per_sequence"] = round(predicted["seconds_per_sequence"], 3)
        forecasts[row] = {task: folder for task in tasks}
    return forecasts


def instance_rows(record: DemoRecord) -> set[str]:
    """The zoo rows that forecast flow, hence 3D instances (rows of the VPQ table)."""
    return {row for row, info in record.zoo.items() if info.get("flow") and "error" not in info}


def zoo_section(config: DemoConfig, record: DemoRecord, tables: str) -> list[str]:
    """The report's section on the zoo rows: which entry, trained how and on which world."""
    if not record.zoo:
        return []
    lines = ["## Model zoo rows", "",
             f"Rows marked \"{ZOO_SUFFIX.strip()}\" are the package's shipped models (`cam4docc.zoo`), trained "
             "before this run by the command below on a synthetic world of another seed, and forecasting this "
             "run's world; the other learned rows were trained here, in this run's budget.", "",
             "| row | entry | trained on task | steps | minutes | world seed (scenes) | logit adjustment | commit |",
             "|---|---|--:|--:|--:|---|--:|---|"]
    for row, info in record.zoo.items():
        lines.append(f"| {row} | {info['entry']} | {info['task']} | {info['steps']} | {info['minutes']} | "
                     f"{info['world_seed']} ({info['world_scenes']}) | {info.get('logit_adjustment', 0.0):g} | "
                     f"{str(info['commit'])[:12]} |")
    lines += [f"- {row}: not forecast here: {info['error']}" for row, info in record.zoo.items() if "error" in info]
    commands = sorted({str(info["command"]) for info in record.zoo.values()})
    lines += ["", "Trained by: " + "; ".join(f"`{command}`" for command in commands) + "."]
    chosen = sorted({str(info["decision_command"]) for info in record.zoo.values() if info.get("decision_command")})
    if chosen:
        lines += ["", "Logit adjustment (the decision rule, `model.logit_adjustment`) chosen on the training world by: "
                  + "; ".join(f"`{command}`" for command in chosen) + "."]
    seen = [row for row, info in record.zoo.items() if info["world_seed"] == config.seed]
    if seen:
        lines += ["", f"Warning: {', '.join(seen)} trained on a world of this run's seed ({config.seed}): "
                      "these rows are not scored on an unseen world; run the demo with another --seed."]
    return lines


def trained_here(record: DemoRecord) -> list[str]:
    """The learned rows that this run trained and scored."""
    return sorted({run.method for run in record.runs if run.scored})


def summary_line(record: DemoRecord, report: Any) -> str:
    """The demo's last line: done, and whether any method was trained here."""
    if trained_here(record):
        return f"done: {report}"
    zoo_rows: dict[str, Any] = {row: info for row, info in record.zoo.items() if "error" not in info}
    learned = f"the learned rows are the zoo's ({', '.join(zoo_rows)})" if zoo_rows else "there is no learned row"
    return (f"done, but NO method was trained here (every run was skipped or failed; see the notes): {learned}: "
            f"{report}")
