"""The demo's "Occ3D protocol" section (docs/occ3d.md): OccWorld's semantic forecasting protocol
on a synthetic world of its own, both tracks: occupancy input and camera input.

The Occ3D windows need 5 input + 6 future key frames, more than the demo's Cam4DOcc world has
(``--frames``, default 10), so the section synthesises a second world of ``occ3d_frames`` key
frames a scene (the demo's seed and scenes) with its Occ3D tree, builds every sliding window
(``windows=all``), and scores on its val windows, in each future frame's own ego frame:

- ``copy-present`` and ``constant-velocity`` (references: ``models.baselines.occ3d_references``);
- ``occupancy extrapolation``: the forecaster's base alone, what it forecasts untrained;
- the learned occupancy-input forecaster (``models.occ3d_forecaster``) trained here on the train
  windows for ``train_minutes`` (a share of the budget; skipped, with the reason, when too small);
- the zoo's entry of that forecaster (``zoo.occ3d``), trained before on a world of another seed;
- the camera track: the zoo's camera-track networks (``zoo.occ3d_camera``: OCFNet, OccProphet),
  trained on a world of another seed, forecasting the 18 labels from the six cameras of the input
  frames alone; they only forecast here (a camera model needs more than the section's minute).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from cam4docc.demo.budget import Clock
from cam4docc.demo.config import DemoConfig
from cam4docc.demo.record import DemoRecord

#: The share of the demo's budget its Occ3D forecaster may train (1 min of the default 15).
TRAIN_SHARE = 1.0 / 15.0
#: Below this many minutes (and without ``--max-steps``) the forecaster is not trained here.
MIN_TRAIN_MINUTES = 0.1
#: The line under the table that says which rows are which track.
TRACKS = ("tracks: occupancy input (the ground-truth labels of the input frames): every row but the camera "
          "track's; camera input (the six cameras of the input frames, as OccWorld-D / PreWorld): {camera}")
REFERENCES = ("copy-present", "constant-velocity")
#: The forecaster's base alone (untrained: the present's objects moved on, occupancy only).
BASE_ROW = "occupancy extrapolation"
LEARNED_ROW = "Occ3D forecaster"


def make_occ3d_root(folder: Path, seed: int, scenes: int, frames: int, image_size: tuple[int, int] = (90, 160),
                    workers: int = 1, progress: bool = False):
    """A synthetic world in ``folder/world`` with its Occ3D tree, built into ``folder/built`` with
    every sliding window (``windows=all``); returns (``Occ3DRoot``, the world's description)."""
    from cam4docc.builder.occ3d_build import Occ3DBuildConfig, run_occ3d_build
    from cam4docc.io.occ3d_root import Occ3DRoot
    from cam4docc.sources.occ3d import open_occ3d
    from cam4docc.synthetic import generate
    from cam4docc.synthetic.occ3d_format import write_occ3d_tree

    info = generate(folder / "world", "mini", seed=seed, num_scenes=scenes, frames_per_scene=frames,
                    image_size=tuple(image_size), workers=workers, progress=progress)
    write_occ3d_tree(info.dataroot, info.version)
    run_occ3d_build(open_occ3d(str(info.dataroot), info.version), folder / "built", Occ3DBuildConfig(windows="all"),
                    workers=workers, progress=progress)
    root = Occ3DRoot(folder / "built")
    world = {"seed": seed, "scenes": scenes, "frames_per_scene": frames, "val_scenes": info.splits["val"],
             "windows": {split: len(root.sequences(split)) for split in ("train", "val")}}
    return root, world


def train_minutes(config: DemoConfig) -> tuple[float, str | None]:
    """(minutes the forecaster trains, None) or (0, why it is not trained here)."""
    minutes = min(config.occ3d_train_minutes, TRAIN_SHARE * config.minutes)
    if minutes < MIN_TRAIN_MINUTES and config.max_steps is None:
        return 0.0, (f"a budget of {config.minutes:g} min gives it {minutes * 60:.0f} s "
                     f"(< {MIN_TRAIN_MINUTES * 60:.0f} s); the zoo row is its trained forecast")
    return minutes, None


def run_occ3d(config: DemoConfig, out: Path, clock: Clock, record: DemoRecord) -> str | None:
    """Run the section; fills ``record.occ3d`` and writes ``OUT/results/occ3d.json``; returns the
    table (with the camera-track line) to print, or None when ``config.occ3d`` is off."""
    import torch

    from cam4docc.engine.eval_occ3d import evaluate_occ3d, report
    from cam4docc.engine.train_occ3d import train_forecaster, write_base_forecasts, write_forecasts
    from cam4docc.io.atomic import atomic_write_json

    if not config.occ3d:
        return None
    device = "cuda" if torch.cuda.is_available() else "cpu"
    folder = out / "occ3d"
    clock.say(f"Occ3D protocol: a world of {config.scenes} scenes x {config.occ3d_frames} key frames with its "
              "Occ3D tree, every window of 5 + 6 key frames")
    started = time.monotonic()
    root, world = make_occ3d_root(folder, config.seed, config.scenes, config.occ3d_frames, config.image_size,
                                  config.workers)
    info: dict[str, Any] = {"world": world, "seconds": {"world_s": round(time.monotonic() - started, 1)}}
    record.occ3d = info
    if not world["windows"]["train"] or not world["windows"]["val"]:
        info["error"] = f"the world gave {world['windows']} windows: nothing to train or score"
        return f"Occ3D protocol: not run: {info['error']}"
    methods = {name: f"@{name}" for name in REFERENCES}
    write_base_forecasts(root, folder / "pred" / "base", "val")
    methods[BASE_ROW] = str(folder / "pred" / "base")
    minutes, why = train_minutes(config)
    info["not_run"] = {}
    if why:
        info["not_run"][LEARNED_ROW] = why
    else:
        clock.say(f"  {LEARNED_ROW}: training {minutes:.2f} min on {world['windows']['train']} train windows")
        model, log = train_forecaster(root, minutes=minutes, split="train", max_steps=config.max_steps,
                                      seed=config.seed, device=device)
        info["train"] = {k: log[k] for k in ("steps", "seconds", "windows", "crop", "lr")}
        info["train"]["last_losses"] = [round(v, 4) for v in log["losses"][-5:]]
        write_forecasts(model, root, folder / "pred" / "learned", "val", device)
        methods[LEARNED_ROW] = str(folder / "pred" / "learned")
    zoo_forecast(root, folder, config, methods, info, device)
    camera_zoo_forecast(root, folder, config, methods, info, device)
    clock.say(f"  scoring {len(methods)} forecasts of {world['windows']['val']} val windows (OccWorld's metric)")
    results = evaluate_occ3d(root, methods, "val", progress=False)
    info["results"] = {name: {k: result[k] for k in ("mIoU", "IoU", "windows", "mask", "class_mean")}
                       for name, result in results.items()}
    atomic_write_json(out / "results" / "occ3d.json", {"world": world, "methods": results})
    info["figure"] = str(draw_window(root, methods, folder / "forecast.png"))
    info["table"] = report(results)
    info["seconds"]["total_s"] = round(time.monotonic() - started, 1)
    notes = [f"{row}: not run: {reason}" for row, reason in info["not_run"].items()]
    return "\n".join([info["table"], *notes, tracks_line(methods, info)])


def tracks_line(methods: dict[str, str], info: dict) -> str:
    """``TRACKS`` naming the camera-track rows of ``methods`` (or saying there is none)."""
    rows = [row for row in info.get("camera_zoo", {}) if row in methods]
    return TRACKS.format(camera=", ".join(rows) if rows else "none (no camera-track zoo entry ran)")


def camera_zoo_forecast(root, folder: Path, config: DemoConfig, methods: dict[str, str], info: dict,
                        device: str) -> None:
    """Each camera-track zoo entry forecasting the val windows as "<its method> (zoo)" (e.g.
    "camera OCFNet (zoo)"), or why not; ``info["camera_zoo"]``: {row: its provenance}."""
    from cam4docc.data.config import DataError
    from cam4docc.demo.zoo_rows import zoo_row
    from cam4docc.engine.predict_occ3d_camera import write_camera_forecasts
    from cam4docc.zoo import ZooError
    from cam4docc.zoo.occ3d_camera import camera_entries, load_camera_entry

    info["camera_zoo"] = {}
    try:
        entries = camera_entries()
    except ZooError as error:
        info["not_run"]["camera track (zoo)"] = f"{type(error).__name__}: {error}"
        return
    for listed in entries:
        row = zoo_row(listed.provenance.get("method", listed.name))
        started = time.monotonic()
        where = folder / "pred" / listed.name
        try:
            entry, camera_config, model, profile = load_camera_entry(listed.name)
            write_camera_forecasts(model, camera_config, profile, root, where, "val", device)
        except (ZooError, DataError, ValueError, RuntimeError) as error:  # stale, or another window length
            info["not_run"][row] = f"{type(error).__name__}: {error}"
            continue
        methods[row] = str(where)
        world = entry.provenance.get("world", {})
        info["camera_zoo"][row] = {
            "entry": entry.name, "command": entry.provenance.get("command"), "steps": entry.provenance.get("steps"),
            "minutes": entry.provenance.get("minutes"), "world_seed": world.get("seed"),
            "commit": entry.provenance.get("commit"), "unseen_world": world.get("seed") != config.seed,
            "forecast_s": round(time.monotonic() - started, 1)}


def zoo_forecast(root, folder: Path, config: DemoConfig, methods: dict[str, str], info: dict, device: str) -> None:
    """The zoo entry's forecast of the val windows as the "<row> (zoo)" method, or why not."""
    from cam4docc.demo.zoo_rows import zoo_row
    from cam4docc.engine.train_occ3d import write_forecasts
    from cam4docc.zoo import ZooError
    from cam4docc.zoo.occ3d import load_forecaster

    row = zoo_row(LEARNED_ROW)
    try:
        entry, model = load_forecaster()
        write_forecasts(model.to(device), root, folder / "pred" / "zoo", "val", device)
    except (ZooError, ValueError, RuntimeError) as error:  # none shipped, stale, or another window length
        info["not_run"][row] = f"{type(error).__name__}: {error}"
        return
    methods[row] = str(folder / "pred" / "zoo")
    world = entry.provenance.get("world", {})
    info["zoo"] = {"entry": entry.name, "command": entry.provenance.get("command"), "steps": entry.provenance.get(
        "steps"), "minutes": entry.provenance.get("minutes"), "world_seed": world.get("seed"),
        "commit": entry.provenance.get("commit"), "unseen_world": world.get("seed") != config.seed}


def draw_window(root, methods: dict[str, str], path: Path) -> Path:
    """``forecast_figure`` of the first val window: the truth and every method at 1 / 2 / 3 s."""
    from cam4docc.io.occ3d import forecast_path, read_forecast
    from cam4docc.models.baselines.occ3d_references import reference_forecast
    from cam4docc.viz.occ3d import forecast_figure

    sid = root.sequences("val")[0]
    forecasts = {name: reference_forecast(root, sid, where[1:]) if where.startswith("@")
                 else read_forecast(forecast_path(where, sid), root.num_future) for name, where in methods.items()}
    return forecast_figure(root.future(sid).semantics, forecasts, path, title=f"Occ3D window {sid} (val)")


def occ3d_section(config: DemoConfig, record: DemoRecord, tables: str) -> list[str]:
    """The report's "Occ3D protocol" section (``report.SECTIONS``)."""
    info = record.occ3d
    if not info:
        return []
    world = info["world"]
    lines = ["## Occ3D protocol", "",
             f"OccWorld's semantic forecasting protocol (docs/occ3d.md): 5 input key frames (2 s) -> 6 future (3 s), "
             f"200 x 200 x 16 voxels of 0.4 m, 18 labels, mIoU and IoU (%) at 1 / 2 / 3 s, pooled over the val "
             f"windows; on a world of its own ({world['scenes']} scenes x {world['frames_per_scene']} key frames, "
             f"seed {world['seed']}: {world['windows']['train']} train / {world['windows']['val']} val windows). "
             "Occupancy-input track: every row but the camera rows reads the ground-truth labels of the input "
             "frames (the references also the known future ego poses; constant-velocity the boxes). Camera track: "
             "the camera rows read the six cameras of the input frames alone.", ""]
    if "error" in info:
        return lines + [f"Not run: {info['error']}."]
    lines += ["```", info["table"], "```", ""]
    if "train" in info:
        train = info["train"]
        lines.append(f"- {LEARNED_ROW}: trained here {train['steps']} steps in {train['seconds']:.0f} s on "
                     f"{train['windows']} train windows (crops of {train['crop']} cells).")
    if "zoo" in info:
        zoo = info["zoo"]
        lines.append(f"- {LEARNED_ROW} (zoo): entry {zoo['entry']}, {zoo['steps']} steps / {zoo['minutes']} min on a "
                     f"world of seed {zoo['world_seed']}, by `{zoo['command']}`"
                     + ("" if zoo["unseen_world"] else f" (Warning: this run's seed {config.seed}: not unseen)") + ".")
    for row, camera in info.get("camera_zoo", {}).items():
        lines.append(f"- {row}, the camera track: entry {camera['entry']}, {camera['steps']} steps / "
                     f"{camera['minutes']} min on a world of seed {camera['world_seed']}, by `{camera['command']}`; "
                     "it reads the six cameras of the 5 input key frames (no labels)"
                     + ("" if camera["unseen_world"] else f" (Warning: this run's seed {config.seed}: not unseen)")
                     + ".")
    lines += [f"- {row}: not run: {reason}." for row, reason in info.get("not_run", {}).items()]
    lines += ["", f"![Occ3D forecasts]({Path(info['figure']).relative_to(Path(config.out))})"]
    return lines
