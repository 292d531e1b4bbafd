"""The Occ3D protocol's occupancy-input track on an unseen synthetic world (docs/occ3d.md).

Makes a synthetic world of ``--scenes`` x ``--frames`` key frames (seed ``--seed``; the last 20 %
of its scenes are val) with its Occ3D-nuScenes tree, builds every sliding window of 5 + 6 key
frames (``occ3d.windows=all``), trains the occupancy-input forecaster
(``models.occ3d_forecaster``, ``engine.train_occ3d.train_forecaster``) on the train windows for
``--minutes`` of wall time, writes its forecasts of the val windows, and scores them with
OccWorld's metric (no mask, unseen classes count 1) beside the references copy-present,
static-ego and constant-velocity and the forecaster's base alone (``occupancy extrapolation``:
what it forecasts untrained): mIoU and IoU (%) at 1 / 2 / 3 s and their mean.

``--png`` (default OUT/forecast.png) draws one val window: the truth and every method at
1 / 2 / 3 s, the top label of each voxel column. ``--save-zoo`` writes the trained model as the
zoo entry ``occ3d-forecaster`` (``cam4docc.zoo.occ3d``) with its provenance; ship one trained on a
world whose seed is not the demo's (0), so the demo's zoo row is scored on an unseen world.

The last line is the headline: the learned forecaster's mean mIoU over 1 / 2 / 3 s. The camera
track (OCFNet and OccProphet forecasting from the cameras) has its own benchmark,
``benchmarks/bench_occ3d_camera.py``.
"""

from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import make_parser, portable_command, report  # noqa: E402

REFERENCES = ("copy-present", "static-ego", "constant-velocity")
#: The forecaster's base alone (what it forecasts untrained): the present's objects moved on at
#: the velocity the occupancy showed since the frame before, no boxes.
BASE = "occupancy extrapolation"
LEARNED = "Occ3D forecaster"


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--out", default="bench-occ3d", help="working folder (world, built windows, forecasts, PNG)")
    parser.add_argument("--seed", type=int, default=7, help="world seed (the demo's default world is seed 0)")
    parser.add_argument("--scenes", type=int, default=8, help="synthetic scenes (the last 20%% are val)")
    parser.add_argument("--frames", type=int, default=14, help="key frames per scene (a window needs 11)")
    parser.add_argument("--minutes", type=float, default=3.0, help="wall-clock minutes of training")
    parser.add_argument("--crop", type=int, default=96, help="training crops of CROP x CROP cells")
    parser.add_argument("--lr", type=float, default=2e-3, help="AdamW learning rate")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--workers", type=int, default=1, help="processes (synthesis, build)")
    parser.add_argument("--png", default=None, help="picture of one val window (default OUT/forecast.png)")
    parser.add_argument("--save-zoo", action="store_true", help="write the trained model into the model zoo")
    parser.add_argument("--zoo-dir", default=None, help="zoo folder for --save-zoo (default: the package's)")
    args = parser.parse_args()
    if args.scenes < 2 or args.frames < 11 or args.minutes <= 0:
        raise SystemExit("need --scenes >= 2, --frames >= 11, --minutes > 0")
    import torch

    from cam4docc.demo.occ3d import draw_window, make_occ3d_root
    from cam4docc.engine.eval_occ3d import evaluate_occ3d
    from cam4docc.engine.eval_occ3d import report as occ3d_table
    from cam4docc.engine.train_occ3d import train_forecaster, write_base_forecasts, write_forecasts

    torch.set_num_threads(args.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    started = time.monotonic()
    root, world = make_occ3d_root(out, args.seed, args.scenes, args.frames, workers=args.workers)
    world_s = time.monotonic() - started
    print(f"world: {world['windows']['train']} train / {world['windows']['val']} val windows "
          f"(val scenes {', '.join(world['val_scenes'])}), {world_s:.0f} s")
    model, log = train_forecaster(root, minutes=args.minutes, split="train", crop=args.crop, lr=args.lr,
                                  device=device)
    print(f"trained {log['steps']} steps in {log['seconds']:.0f} s; loss {sum(log['losses'][:20]) / 20:.3f} "
          f"(first 20) -> {sum(log['losses'][-50:]) / 50:.3f} (last 50)")
    write_forecasts(model, root, out / "pred" / "learned", "val", device)
    write_base_forecasts(root, out / "pred" / "base", "val", model.options["base"])
    methods = {name: f"@{name}" for name in REFERENCES} | {BASE: str(out / "pred" / "base"),
                                                            LEARNED: str(out / "pred" / "learned")}
    results = evaluate_occ3d(root, methods, "val", progress=False)
    print("\n" + occ3d_table(results) + "\n")
    png = draw_window(root, methods, Path(args.png) if args.png else out / "forecast.png")
    scores = {name: {metric: {k: None if v is None else round(v, 2) for k, v in result[metric].items()}
                     for metric in ("mIoU", "IoU")}
              for name, result in results.items()}
    learned, copy = scores[LEARNED], scores["copy-present"]
    train = {k: log[k] for k in ("steps", "seconds", "windows", "crop", "lr", "seed", "balance_offset",
                                 "object_share")}
    figures = {"world": world, "train": train, "scores": scores, "png": str(png), "threads": torch.get_num_threads(),
               "mIoU_mean_over_copy_present": round(learned["mIoU"]["mean"] - copy["mIoU"]["mean"], 2),
               "IoU_mean_over_copy_present": round(learned["IoU"]["mean"] - copy["IoU"]["mean"], 2),
               "minutes": round((time.monotonic() - started) / 60, 1)}
    if args.save_zoo:
        from cam4docc.zoo.occ3d import save_forecaster

        provenance = {"command": portable_command(__file__, sys.argv[1:]),
                      "world": {k: world[k] for k in ("seed", "scenes", "frames_per_scene", "windows")},
                      "steps": log["steps"], "minutes": round(log["seconds"] / 60, 2), "train": train,
                      "val_scores": {k: learned[k] for k in ("mIoU", "IoU")}}
        entry = save_forecaster(model, provenance, **({"zoo_dir": args.zoo_dir} if args.zoo_dir else {}))
        figures["zoo"] = {"weights": str(entry.weights), "bytes": entry.weights.stat().st_size}
    report("occ3d_forecaster_mIoU_mean", learned["mIoU"]["mean"], "%", figures, args.json)


if __name__ == "__main__":
    main()
