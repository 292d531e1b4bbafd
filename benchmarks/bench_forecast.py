"""Learning benchmark: do the forecasters learn to see objects and move them in scenes they never trained on?

Synthesises a world of ``--scenes`` scenes of the demo's kind (``--frames`` key frames, 90 x 160
images; the last 20 % of the scenes are the val split, so no val scene is seen in training;
``--seed``), builds its labels, trains OCFNet-dagger, OccProphet, the static world and PowerBEV-3D
(PowerBEV's network; the tiny presets) for the same ``--steps`` optimiser steps each, and scores
each on the val split by the protocol at ``--evals`` evenly spaced points of its training (the last:
its final weights): task 1 IoU_c, IoU_f, the IoU_f of its own t = 0 forecast held still and the
motion gain (IoU_f / held IoU_f; ``cam4docc.metrics.motion``), beside the ceiling of the model grid
(``cam4docc predict --reference coarse-oracle``). Prints the table, writes ``--json`` and a PNG of
the learning curves (``--png``, default OUT/curves.png). ``--save-zoo`` writes the final models into
the model zoo (``cam4docc.zoo``) with their provenance; the shipped zoo's commands (a finer-feature
recipe, given as overrides, and their steps) are in docs/training.md, "The shipped zoo".

Overrides go to every method's training (``optim.lr=2e-3``), or to one (``ocfnet-dagger:optim.lr=2e-3``).
A smoke run: ``--scenes 3 --frames 7 --steps 4 --evals 1 --methods static-world``.

The world of the defaults (40 scenes: 128 train / 32 val sequences) takes about 3 min to
synthesise and build on 2 cores (``--reuse-world`` keeps the one an earlier run with the same
world flags left in ``--out``). A default run takes about 40 min on 2 cores, from the measured
parts of the zoo's run (500 steps, 2 points: 18.1 min; docs/training.md, "Learning benchmark and
model zoo"); the JSON records the wall and CPU minutes each run took.
"""

from __future__ import annotations

import json
import resource
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import lightning as L

from cam4docc.demo.methods import BUILTIN_METHODS, Method

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import make_parser, portable_command, report  # noqa: E402

#: Task the figures are reported on (the paper's headline task; every model's GMO output is one).
SCORED_TASK = 1
#: The ceiling's experiment preset: the model grid and block rule of every method here.
GRID_PRESET = "tiny"


#: The benchmarked methods: the demo's rows of the same keys (zoo and demo share them).
METHODS = tuple(m for key in ("ocfnet-dagger", "occprophet", "static-world", "powerbev3d")
                for m in BUILTIN_METHODS if m.key == key)


def cpu_seconds() -> float:
    """CPU seconds of this process and its finished children (data workers, synthesis): a cost
    that other load on the machine changes less than wall time."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def method_overrides(overrides: list[str], keys: list[str]) -> dict[str, list[str]]:
    """``[KEY:]section.key=value`` arguments -> {method key: its overrides, in order}; a KEY
    that is no method's is an error."""
    per_method: dict[str, list[str]] = {key: [] for key in keys}
    for item in overrides:
        head, sep, rest = item.partition(":")
        if sep and "=" not in head:
            if head not in per_method:
                raise SystemExit(f"override {item!r}: {head!r} is not one of the methods {', '.join(keys)}")
            per_method[head].append(rest)
        else:
            for key in keys:
                per_method[key].append(item)
    return per_method


def curve_steps(total_steps: int, evals: int) -> list[int]:
    """The steps at which a learning curve is scored: ``evals`` evenly spaced steps ending at
    ``total_steps`` (each once, ascending)."""
    return sorted({max(1, round(total_steps * (i + 1) / evals)) for i in range(evals)})


class StepCheckpoints(L.Callback):
    """Saves the weights at the given optimiser steps (``FOLDER/stepNNNNNN.ckpt``) and records
    the training seconds it took to reach each (``seconds``: {step: s}) and the end (``last``)."""

    def __init__(self, folder: Path, steps: list[int]):
        self.folder, self.steps, self.seconds, self.started = folder, set(steps), {}, time.monotonic()
        self.last = (0, 0.0)  # (global step, seconds) when training ended

    def on_train_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self.started = time.monotonic()

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, *args: Any) -> None:
        step = int(trainer.global_step)
        if step in self.steps and step not in self.seconds:
            self.seconds[step] = round(time.monotonic() - self.started, 1)
            trainer.save_checkpoint(self.folder / f"step{step:06d}.ckpt", weights_only=True)

    def on_train_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self.last = (int(trainer.global_step), round(time.monotonic() - self.started, 1))


class StepProgress(L.Callback):
    """Prints the optimiser step and the minutes so far at every tenth of a ``total``-step run, so
    the log of an hour-long run shows that it goes on and how fast (the progress bar is off there)."""

    def __init__(self, name: str, total: int):
        self.name, self.total, self.every, self.started = name, total, max(total // 10, 1), time.monotonic()

    def on_train_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self.started = time.monotonic()

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, *args: Any) -> None:
        step = int(trainer.global_step)
        if step % self.every == 0 and step > 0:
            print(f"{self.name}: step {step} / {self.total}, {(time.monotonic() - self.started) / 60:.1f} min",
                  flush=True)


def make_world(out: Path, seed: int, scenes: int, frames: int, workers: int, reuse: bool = False,
               image_size: tuple[int, int] = (90, 160)) -> tuple[Path, dict[str, Any]]:
    """Synthesise and build the world (with ``reuse``, keep OUT's when made by the same flags;
    ``image_size`` H x W pixels: the labels of a seed do not depend on it); returns the built root
    and the world's record."""
    from cam4docc import io
    from cam4docc.builder.config import BuildConfig
    from cam4docc.builder.runner import run_build
    from cam4docc.io.atomic import atomic_write_json
    from cam4docc.sources import open_source
    from cam4docc.synthetic import generate

    world = {"preset": "mini", "seed": seed, "scenes": scenes, "frames_per_scene": frames,
             "image_size": list(image_size)}
    record_path, built = out / "world.json", out / "built"
    if reuse and record_path.is_file() and (built / "index.json").is_file():
        previous = json.loads(record_path.read_text())
        try:
            io.read_index(built)  # built by this version of the label format
        except ValueError:
            previous = {}
        if {k: previous.get(k) for k in world} == world:
            print(f"reusing the world in {out} ({previous['train']} train / {previous['val']} val sequences)")
            return built, previous
    shutil.rmtree(built, ignore_errors=True)
    started = time.monotonic()
    info = generate(out / "world", preset="mini", seed=seed, num_scenes=scenes, frames_per_scene=frames,
                    image_size=tuple(image_size), workers=workers, overwrite=True, progress=False)
    synth_s = time.monotonic() - started
    source = open_source("nuscenes", str(info.dataroot), info.version, str(info.occupancy_root), None)
    run_build(source, built, BuildConfig(), workers=workers)
    world.update(train=len(io.list_sequences(built, "train")), val=len(io.list_sequences(built, "val")),
                 val_scenes=info.splits["val"], synth_s=round(synth_s, 1),
                 build_s=round(time.monotonic() - started - synth_s, 1))
    atomic_write_json(record_path, world)
    print(f"world: {scenes} scenes, {world['train']} train / {world['val']} val sequences "
          f"(synth {world['synth_s']} s, build {world['build_s']} s)")
    return built, world


def score(built: Path, pred_dir: Path, split: str = "val") -> dict[str, Any]:
    """Task-1 figures of the forecasts in ``pred_dir`` on ``split`` (percent; gain a ratio)."""
    from cam4docc.engine.evaluate import evaluate

    result = evaluate(built, pred_dir, SCORED_TASK, split=split, progress=False)
    return {"IoU_c": result["IoU_c"]["GMO"], "IoU_f": result["IoU_f"]["GMO"],
            "held_IoU_f": result["held_IoU_f"]["GMO"], "motion_gain": result["motion_gain"]["GMO"]}


def train_method(method: Method, task: int, steps: int, built: Path, out: Path, overrides: list[str],
                 workers: int, curve: list[int]) -> dict[str, Any]:
    """Train ``method`` for ``steps`` optimiser steps, saving the weights at the ``curve`` steps
    (``OUT/curve/``); returns train()'s result with ``settings`` and ``curve_seconds`` ({step: s})."""
    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.train import train

    settings = [f"task={task}", f"trainer.max_steps={steps}", "trainer.max_epochs=100000",
                "trainer.limit_val_batches=0", "trainer.progress_bar=false", f"data.workers={workers}",
                "data.cache=true", *overrides]
    config = load_experiment(method.preset, settings)
    print(f"{method.name}: training {steps} steps on task {task} ({method.preset} {' '.join(overrides)})", flush=True)
    checkpoints = StepCheckpoints(out / "curve", curve[:-1])  # the last point is the run's last checkpoint
    cpu_started = cpu_seconds()
    result = train(config, built, out, callbacks=[checkpoints, StepProgress(method.name, steps)])
    result.update(settings=settings, curve_seconds=checkpoints.seconds, last_seconds=checkpoints.last[1],
                  cpu_s=round(cpu_seconds() - cpu_started, 1))
    return result


def learning_curve(method: Method, run: dict[str, Any], run_dir: Path, built: Path, pred_root: Path) -> list[dict]:
    """Score the run's curve checkpoints and its last one on the val split: one point each
    (steps, minutes of training to reach them, task-1 figures)."""
    import torch

    from cam4docc.engine.predict import predict

    checkpoints = [(step, run_dir / "curve" / f"step{step:06d}.ckpt", seconds)
                   for step, seconds in sorted(run["curve_seconds"].items())]
    checkpoints.append((run["global_step"], Path(run["checkpoint"]), run["last_seconds"]))
    points = []
    for step, path, seconds in checkpoints:
        pred_dir = pred_root / f"step{step:06d}"
        predict(str(path), str(built), str(pred_dir), split="val", workers=0, with_flow=False,
                device="cuda" if torch.cuda.is_available() else "cpu")
        point = {"steps": step, "minutes": round(seconds / 60, 2), **score(built, pred_dir)}
        print(f"  {method.name} @ {step} steps: IoU_c {cell(point['IoU_c'])}, IoU_f {cell(point['IoU_f'])}, "
              f"motion gain {cell(point['motion_gain'])}", flush=True)
        points.append(point)
    return points


def save_to_zoo(method: Method, run: dict[str, Any], world: dict[str, Any], zoo_dir: str | None) -> str:
    """The run's last checkpoint -> a zoo entry with its provenance; returns the weights path."""
    from cam4docc import zoo
    from cam4docc.engine.module import load_checkpoint
    from cam4docc.models import build_model

    config, state, _ = load_checkpoint(run["checkpoint"])
    model = build_model(config.model)
    model.load_state_dict(state)
    provenance = {"command": portable_command(__file__, sys.argv[1:]),
                  "world": {k: world[k] for k in ("preset", "seed", "scenes", "frames_per_scene", "image_size",
                                                   "train", "val")},
                  "steps": run["global_step"], "minutes": round(run["elapsed_s"] / 60, 2), "flow": method.flow,
                  "overrides": run["settings"], "val_scores": run["curve"][-1]}
    entry = zoo.save(model, config, method.key, method.name, provenance, **({"zoo_dir": zoo_dir} if zoo_dir else {}))
    return str(entry.weights)


def cell(value: float | None, digits: int = 2) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def format_table(curves: dict[str, list[dict[str, Any]]], ceiling: dict[str, Any], world: dict[str, Any]) -> str:
    """The learning curves as text: one line per method and scored point, then the ceiling."""
    lines = [f"Task {SCORED_TASK} (GMO), val split: {world['val']} sequences of {len(world.get('val_scenes', []))} "
             f"unseen scenes (seed {world['seed']}); trained on {world['train']} sequences",
             f"{'method':<32} {'steps':>6} {'min':>6} {'IoU_c':>7} {'IoU_f':>7} {'held IoU_f':>10} {'motion gain':>11}"]
    lines.append("-" * len(lines[-1]))
    for name, points in curves.items():
        for p in points:
            lines.append(f"{name:<32} {p['steps']:>6} {p['minutes']:>6.1f} {cell(p['IoU_c']):>7} {cell(p['IoU_f']):>7} "
                         f"{cell(p['held_IoU_f']):>10} {cell(p['motion_gain']):>11}")
    lines.append(f"{'coarse-oracle (ceiling)':<32} {'--':>6} {'--':>6} {cell(ceiling['IoU_c']):>7} "
                 f"{cell(ceiling['IoU_f']):>7} {cell(ceiling['held_IoU_f']):>10} {cell(ceiling['motion_gain']):>11}")
    return "\n".join(lines)


def plot_curves(curves: dict[str, list[dict[str, Any]]], ceiling: dict[str, Any], path: Path) -> None:
    """A PNG of the learning curves: IoU_c, IoU_f and motion gain against steps, the ceiling dashed."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(13, 4), dpi=100)
    FigureCanvasAgg(figure)
    for axis, (key, title) in zip(figure.subplots(1, 3), (("IoU_c", "IoU_c (t = 0), %"), ("IoU_f", "IoU_f, %"),
                                                          ("motion_gain", "motion gain (IoU_f / held)"))):
        for name, points in curves.items():
            axis.plot([p["steps"] for p in points], [p[key] if p[key] is not None else float("nan") for p in points],
                      marker="o", label=name)
        if ceiling.get(key) is not None:
            axis.axhline(ceiling[key], linestyle="--", color="grey", label="coarse-oracle (ceiling)")
        if key == "motion_gain":
            axis.axhline(1.0, linestyle=":", color="black", linewidth=0.8)
        axis.set(title=title, xlabel="optimiser steps")
        axis.grid(alpha=0.3)
    figure.axes[0].legend(fontsize=8)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--out", default="bench-forecast", help="working folder (world, runs, forecasts, PNG)")
    parser.add_argument("--seed", type=int, default=2026, help="world seed (the demo's default world is seed 0)")
    parser.add_argument("--scenes", type=int, default=40, help="synthetic scenes (the last 20%% are val)")
    parser.add_argument("--frames", type=int, default=10, help="key frames per scene (a sequence needs 7)")
    parser.add_argument("--steps", type=int, default=1200, help="optimiser steps of every method")
    parser.add_argument("--evals", type=int, default=4, help="scored points of each learning curve")
    parser.add_argument("--task", type=int, default=1, choices=(1, 2, 3, 4),
                        help="training task (PowerBEV-3D trains on the GMO-only task of the same labels)")
    parser.add_argument("--methods", nargs="+", default=[m.key for m in METHODS], choices=[m.key for m in METHODS])
    parser.add_argument("--workers", type=int, default=2, help="processes (synthesis, build, data loading)")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch threads (default 0: 1 or one per core, whichever a probe finds faster now)")
    parser.add_argument("--reuse-world", action="store_true",
                        help="keep OUT's world when an earlier run made it with the same world flags (and this code)")
    parser.add_argument("--png", default=None, help="learning-curve figure (default OUT/curves.png)")
    parser.add_argument("--save-zoo", action="store_true", help="write the final models into the model zoo")
    parser.add_argument("--zoo-dir", default=None, help="zoo folder for --save-zoo (default: the package's)")
    parser.add_argument("overrides", nargs="*", metavar="[METHOD:]key=value", help="training config overrides")
    args = parser.parse_args()
    if args.scenes < 2 or args.frames < 7 or args.steps < 1 or args.evals < 1:
        raise SystemExit("need --scenes >= 2, --frames >= 7, --steps >= 1, --evals >= 1")
    import torch

    from cam4docc.demo.threads import choose_threads

    # one thread per core only when that is clearly faster under the load present (cam4docc.demo.threads)
    threads, measured = (args.threads, {}) if args.threads > 0 else choose_threads()
    torch.set_num_threads(threads)
    print(f"torch threads: {threads} {measured.get('probe_s', '')}")
    methods = [m for m in METHODS if m.key in args.methods]
    overrides = method_overrides(args.overrides, [m.key for m in methods])
    out = Path(args.out)
    started = time.monotonic()
    built, world = make_world(out, args.seed, args.scenes, args.frames, args.workers, args.reuse_world)

    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.reference import predict_reference

    shutil.rmtree(out / "runs", ignore_errors=True)  # a fresh start for every method's run and forecasts
    shutil.rmtree(out / "pred", ignore_errors=True)
    predict_reference(built, out / "pred" / "coarse-oracle", "coarse-oracle", SCORED_TASK, split="val",
                      with_flow=False, progress=False, config=load_experiment(GRID_PRESET, [f"task={SCORED_TASK}"]))
    ceiling = score(built, out / "pred" / "coarse-oracle")
    print(f"coarse-oracle ceiling ({GRID_PRESET} grid): IoU_c {cell(ceiling['IoU_c'])}, IoU_f {cell(ceiling['IoU_f'])}")
    curves, runs, zoo_files = {}, {}, {}
    for method in methods:
        task = {3: 1, 4: 2}.get(args.task, args.task) if method.gmo_only else args.task
        run_dir = out / "runs" / f"{method.key}_task{task}"
        run = train_method(method, task, args.steps, built, run_dir, overrides[method.key], args.workers,
                           curve_steps(args.steps, args.evals))
        cpu_started = cpu_seconds()
        run["curve"] = curves[method.name] = learning_curve(method, run, run_dir, built, out / "pred" / method.key)
        run["scoring_cpu_s"] = round(cpu_seconds() - cpu_started, 1)
        runs[method.name] = {k: run[k] for k in ("status", "global_step", "epochs", "elapsed_s", "cpu_s",
                                                 "scoring_cpu_s", "settings")}
        if args.save_zoo:
            zoo_files[method.name] = save_to_zoo(method, run, world, args.zoo_dir)

    table = format_table(curves, ceiling, world)
    print("\n" + table + "\n")
    png = Path(args.png) if args.png else out / "curves.png"
    plot_curves(curves, ceiling, png)
    first = methods[0]
    report(f"{first.key}_IoU_f_task{SCORED_TASK}", curves[first.name][-1]["IoU_f"], "%", {
        "world": world, "steps": args.steps, "task": args.task, "scored_task": SCORED_TASK, "ceiling": ceiling,
        "curves": curves, "runs": runs, "zoo": zoo_files, "png": str(png),
        "minutes": round((time.monotonic() - started) / 60, 1), "cpu_minutes": round(cpu_seconds() / 60, 1),
        "threads": torch.get_num_threads(),
    }, args.json)


if __name__ == "__main__":
    main()
