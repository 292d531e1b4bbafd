"""The Occ3D protocol's camera track on synthetic worlds (docs/occ3d.md, "The camera track").

Makes a training world (``--seed``, ``--scenes`` x ``--frames`` key frames, the last 20 % of its
scenes val) and an unseen world of another seed (``--unseen-seed``, every window of it scored),
each with its Occ3D tree and every sliding window of 5 + 6 key frames; trains the camera-track
OCFNet (``engine.train_occ3d_camera``, preset ``occ3d/ocfnet_camera``: 18 classes from the six
cameras at 1.6 m, decoded to 0.4 m) on the train windows for ``--minutes`` of wall time
(checkpoint ``OUT/camera/checkpoints/last.pt``; ``--resume`` continues it; ``--config
occ3d/occprophet_camera``: OccProphet instead), writes its forecasts
and scores them with OccWorld's metric (no mask, unseen classes count 1) beside:

- copy-present and constant-velocity (references; constant-velocity knows the boxes and poses);
- occupancy extrapolation and the zoo's occupancy-input forecaster (``Occ3D forecaster (zoo)``,
  trained on a world of seed 7): they read the ground-truth labels of the input frames;
- ``coarse oracle``: the true labels of the future frames taken to the model's resolution
  (present frame, 1.6 m) and decoded as the camera model's forecasts are: the ceiling that the
  model's grid sets.

Prints both tables (val windows of the training world; all windows of the unseen world).
``--save-zoo`` writes the trained model as the zoo entry ``occ3d-camera-ocfnet``
(``cam4docc.zoo.occ3d_camera``) with its provenance; ship one trained on a world whose seed is not
the demo's (0). The last line is the headline: the camera model's mean mIoU on the unseen world.
"""

from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import make_parser, portable_command, report  # noqa: E402

ORACLE = "coarse oracle"
REFERENCES = ("copy-present", "constant-velocity")


def coarse_oracle(root, out: Path, split, factor: int, rule: str, profile) -> str:
    """Write the coarse oracle's forecasts (module docstring) of ``split`` into ``out``."""
    import numpy as np

    from cam4docc.data.occ3d_camera import UNKNOWN, present_targets
    from cam4docc.engine.predict_occ3d_camera import to_protocol_frames
    from cam4docc.io.occ3d import forecast_path, write_forecast

    for sid in root.sequences(split):
        classes = present_targets(root, sid, root.num_future, factor, rule)[1:]
        classes = np.where(classes == UNKNOWN, 0, classes).astype(np.uint8)
        write_forecast(forecast_path(out, sid), to_protocol_frames(classes, root, sid, factor, profile))
    return str(out)


def camera_row(config) -> str:
    """The table row of the camera model of ``config`` (``zoo.occ3d_camera.ENTRIES``' method)."""
    from cam4docc.zoo.occ3d_camera import ENTRIES

    return ENTRIES.get(config.model.name, (None, f"camera {config.model.name}"))[1]


def score_world(root, split, folder: Path, model, config, profile, device: str) -> dict:
    """Every row's forecasts of ``split`` of ``root`` written under ``folder`` and scored."""
    from cam4docc.engine.eval_occ3d import evaluate_occ3d
    from cam4docc.engine.predict_occ3d_camera import write_camera_forecasts
    from cam4docc.engine.train_occ3d import write_base_forecasts, write_forecasts
    from cam4docc.zoo import ZooError
    from cam4docc.zoo.occ3d import load_forecaster

    methods = {name: f"@{name}" for name in REFERENCES}
    write_base_forecasts(root, folder / "base", split)
    methods["occupancy extrapolation"] = str(folder / "base")
    try:
        _, forecaster = load_forecaster()
        write_forecasts(forecaster.to(device), root, folder / "forecaster", split, device)
        methods["Occ3D forecaster (zoo)"] = str(folder / "forecaster")
    except ZooError as error:
        print(f"Occ3D forecaster (zoo): not run: {error}")
    write_camera_forecasts(model, config, profile, root, folder / "camera", split, device)
    methods[camera_row(config)] = str(folder / "camera")
    methods[ORACLE] = coarse_oracle(root, folder / "oracle", split, config.model.voxel_factor, config.data.block_rule,
                                    profile)
    return evaluate_occ3d(root, methods, split, progress=False)


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--out", default="bench-occ3d-camera", help="working folder (worlds, run, forecasts)")
    parser.add_argument("--seed", type=int, default=11, help="training world seed (the demo's is 0)")
    parser.add_argument("--scenes", type=int, default=16, help="training world scenes (the last 20%% are val)")
    parser.add_argument("--frames", type=int, default=14, help="key frames per scene (a window needs 11)")
    parser.add_argument("--unseen-seed", type=int, default=5, help="the unseen world's seed")
    parser.add_argument("--unseen-scenes", type=int, default=4)
    parser.add_argument("--minutes", type=float, default=30.0, help="wall-clock minutes of training")
    parser.add_argument("--config", default="occ3d/ocfnet_camera",
                        help="camera-track preset: occ3d/ocfnet_camera (default) or occ3d/occprophet_camera")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--resume", action="store_true", help="keep the worlds and continue the checkpoint")
    parser.add_argument("--save-zoo", action="store_true", help="write the trained model into the model zoo")
    parser.add_argument("--zoo-dir", default=None, help="zoo folder for --save-zoo (default: the package's)")
    parser.add_argument("overrides", nargs="*", help="camera config overrides (model.*, data.*, optim.*, train.*)")
    args = parser.parse_args()
    import torch

    from cam4docc.demo.occ3d import make_occ3d_root
    from cam4docc.engine.eval_occ3d import report as occ3d_table
    from cam4docc.engine.train_occ3d_camera import load_camera_config, train_camera
    from cam4docc.io.occ3d_root import Occ3DRoot

    torch.set_num_threads(args.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    out = Path(args.out)
    started = time.monotonic()
    worlds = {}
    for name, seed, scenes in (("train", args.seed, args.scenes), ("unseen", args.unseen_seed, args.unseen_scenes)):
        if args.resume and (out / name / "built").is_dir():
            worlds[name] = Occ3DRoot(out / name / "built")
            continue
        shutil.rmtree(out / name, ignore_errors=True)
        worlds[name], world = make_occ3d_root(out / name, seed, scenes, args.frames)
        print(f"{name} world (seed {seed}): {world['windows']} windows, {time.monotonic() - started:.0f} s", flush=True)
    config = load_camera_config(args.config, [f"train.max_minutes={args.minutes}", *args.overrides])
    camera = camera_row(config)
    model, profile, log = train_camera(config, worlds["train"], out / "camera", resume=args.resume,
                                       progress=lambda line: print(line, flush=True))
    print(f"trained {log['steps']} steps in {log['seconds']:.0f} s on {log['windows']} windows", flush=True)
    results = {"val": score_world(worlds["train"], "val", out / "pred_val", model, config, profile, device),
               "unseen": score_world(worlds["unseen"], None, out / "pred_unseen", model, config, profile, device)}
    for name, result in results.items():
        print(f"\n{name}:\n" + occ3d_table(result) + "\n")
    scores = {world: {name: {metric: {k: None if v is None else round(v, 2) for k, v in r[metric].items()}
                             for metric in ("mIoU", "IoU")} for name, r in result.items()}
              for world, result in results.items()}
    figures = {"train": {k: log[k] for k in ("steps", "seconds", "windows", "device", "depth_targets")},
               "seeds": {"train": args.seed, "unseen": args.unseen_seed}, "scores": scores,
               "minutes": round((time.monotonic() - started) / 60, 1), "threads": torch.get_num_threads()}
    if args.save_zoo:
        from cam4docc.zoo.occ3d_camera import save_camera_entry

        provenance = {"command": portable_command(__file__, sys.argv[1:]),
                      "world": {"seed": args.seed, "scenes": args.scenes, "frames_per_scene": args.frames,
                                "windows": len(worlds["train"].sequences("train"))},
                      "steps": log["steps"], "minutes": round(log["seconds"] / 60, 2), "train": figures["train"],
                      "val_scores": scores["val"][camera], "unseen_scores": scores["unseen"][camera],
                      "unseen_world": {"seed": args.unseen_seed, "scenes": args.unseen_scenes}}
        entry = save_camera_entry(log["checkpoint"], provenance, **({"zoo_dir": args.zoo_dir} if args.zoo_dir else {}))
        figures["zoo"] = {"weights": str(entry.weights), "bytes": entry.weights.stat().st_size}
    report(f"occ3d_{config.model.name}_camera_unseen_mIoU_mean", scores["unseen"][camera]["mIoU"]["mean"], "%", figures,
           args.json)


if __name__ == "__main__":
    main()
