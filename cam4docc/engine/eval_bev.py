"""``cam4docc eval --protocol bev``: PowerBEV's own BEV task (its IoU and VPQ, ``metrics.bev``) on
the BEV forecasts ``cam4docc predict`` writes for a PowerBEV checkpoint (``PRED/bev/``,
``io.bev``), against BEV ground truth drawn from the built root's boxes as PowerBEV draws its
labels (``io.bev.bev_labels``), on each forecast's own BEV grid. Frames t = 0..Nf, as PowerBEV scores.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np
from tqdm import tqdm

from cam4docc import geometry, io
from cam4docc.io import bev
from cam4docc.metrics.bev import BEVIoU, BEVPanoptic

EXAMPLE = "cam4docc eval --protocol bev --data built --pred PowerBEV=preds/powerbev3d --json bev.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The BEV options of ``cam4docc eval`` (used with ``--protocol bev``)."""
    group = parser.add_argument_group("PowerBEV's BEV task (--protocol bev, docs/protocol.md)")
    group.add_argument("--bev-categories", default="powerbev", choices=tuple(bev.CATEGORY_RULES),
                       help="instances in the BEV ground truth: " + "; ".join(
                           f"{k}: {v}" for k, v in bev.CATEGORY_RULES.items()))
    group.add_argument("--bev-poses", default="built", choices=tuple(bev.POSE_RULES),
                       help="boxes of the BEV ground truth: " + "; ".join(
                           f"{k}: {v}" for k, v in bev.POSE_RULES.items()))
    group.add_argument("--bev-crop", type=float, default=None, metavar="METRES",
                       help="score only the cells within +-METRES of the ego in x and y (FIERY's evaluate.py "
                       "'30x30': 15, the cells 70..129 of the 200 x 200 grid); default: the whole grid (PowerBEV's)")


def default_ego_from_lidar() -> np.ndarray:
    """4 x 4: the LiDAR calibration of roots built without ``FrameMeta.ego_from_lidar``
    (``model.powerbev.lidar_in_ego``'s default, nuScenes')."""
    from cam4docc.models.config import PowerBEVConfig

    x, y, z, yaw = PowerBEVConfig().lidar_in_ego
    return geometry.make_transform(geometry.yaw_to_matrix(np.deg2rad(yaw)), (x, y, z))


def _check_writer(pred_dir: str, sequence_id: str, arrays: dict, writer: dict | None) -> None:
    stamp = str(arrays["writer"]) if "writer" in arrays else None
    expected = io.predictions.writer_id(writer) if writer else None
    if stamp != expected:
        raise ValueError(f"{bev.bev_forecast_path(pred_dir, sequence_id)}: written by writer {stamp}, but "
                         f"{pred_dir}/writer.json is writer {expected}: a BEV forecast left from another run")


def _grid_of(forecast: dict) -> tuple:
    return tuple(forecast["x_bound"].tolist()), tuple(forecast["y_bound"].tolist())


def _bounds(folder: str, sequences: list[str]) -> tuple:
    """The BEV grid ((x lower, upper, step), (y ...)) of the first BEV forecast of ``folder``."""
    for sequence_id in sequences:
        if bev.bev_forecast_path(folder, sequence_id).is_file():
            return _grid_of(bev.read_bev_forecast(folder, sequence_id))
    raise ValueError(f"{folder}: no BEV forecasts under {bev.BEV_DIR}/ for these sequences (cam4docc predict of a "
                     "PowerBEV checkpoint writes them)")


def crop_cells(grid: tuple, crop: float | None) -> tuple[slice, slice]:
    """The row and column slices of the cells of ``grid`` ((x lower, upper, step), (y ...)) that
    lie within +-``crop`` metres (all cells when None): FIERY's 30 x 30 m range is ``crop`` 15."""
    if crop is None:
        return slice(None), slice(None)
    slices = []
    for lower, upper, step in grid:
        count = int(round((upper - lower) / step))
        edges = lower + step * np.arange(count + 1)
        inside = np.flatnonzero((edges[:-1] >= -crop - 1e-9) & (edges[1:] <= crop + 1e-9))
        if not len(inside):
            raise ValueError(f"--bev-crop {crop}: no cell of the BEV grid {grid} lies within +-{crop} m")
        slices.append(slice(int(inside[0]), int(inside[-1]) + 1))
    return slices[0], slices[1]


def evaluate_bev(data_root, methods: dict[str, str], split: str | None = "val", categories: str = "powerbev",
                 poses: str = "built", allow_missing: bool = False, progress: bool = True,
                 crop: float | None = None) -> dict[str, Any]:
    """Score the BEV forecasts of ``methods`` ({name: prediction folder}) on the sequences of
    ``split`` (None: all) of the built root ``data_root``, on the cells within +-``crop`` metres
    (``crop_cells``; None: every cell). Returns {name: result} (``BEVIoU`` and ``BEVPanoptic``'s
    ``compute``, percent, with the grid, options and ``missing``: sequences without a forecast,
    scored as empty forecasts). The ground truth is drawn on the whole grid, then cropped."""
    index = io.read_index(data_root)
    sequences = io.list_sequences(data_root, split)
    if not sequences:
        raise ValueError(f"{data_root}: no sequences in split {split!r}")
    frames = index.num_future + 1
    fallback = default_ego_from_lidar()
    writers = {name: io.predictions.read_writer(folder) for name, folder in methods.items()}
    bounds = {name: _bounds(folder, sequences) for name, folder in methods.items()}
    metrics = {name: (BEVIoU(frames), BEVPanoptic(frames)) for name in methods}
    missing = dict.fromkeys(methods, 0)
    for sequence_id in tqdm(sequences, desc="eval bev", unit="sequence", disable=not progress):
        meta = io.read_meta(data_root, sequence_id)
        truth: dict[tuple, np.ndarray] = {}
        for name, folder in methods.items():
            grid = bounds[name]
            if grid not in truth:  # t = 0..Nf
                truth[grid] = bev.bev_labels(meta, *grid, index.source, fallback, categories, poses)[index.num_past:]
            gt = truth[grid]
            path = bev.bev_forecast_path(folder, sequence_id)
            if not path.is_file():
                if not allow_missing:
                    raise ValueError(f"{path}: no BEV forecast of sequence {sequence_id!r} (--allow-missing scores "
                                     "it as empty)")
                missing[name] += 1
                segmentation = instance = np.zeros_like(gt)
            else:
                forecast = bev.read_bev_forecast(folder, sequence_id)
                _check_writer(folder, sequence_id, forecast, writers[name])
                if _grid_of(forecast) != grid:
                    raise ValueError(f"{path}: BEV bounds {_grid_of(forecast)} differ from the folder's first "
                                     f"forecast's {grid}")
                if forecast["segmentation"].shape[0] != frames:
                    raise ValueError(f"{path}: {forecast['segmentation'].shape[0]} frames, the root has "
                                     f"t = 0..{index.num_future}")
                segmentation, instance = forecast["segmentation"], forecast["instance"]
            rows, cols = crop_cells(grid, crop)
            gt, segmentation, instance = (a[:, rows, cols] for a in (gt, segmentation, instance))
            metrics[name][0].update(segmentation, gt > 0)
            metrics[name][1].update(instance, gt)
    results = {}
    for name, (iou, panoptic) in metrics.items():
        x_bound, y_bound = bounds[name]
        results[name] = {"protocol": "bev", **iou.compute(), **panoptic.compute(), "sequences": len(sequences),
                         "frames": f"t = 0..{index.num_future}", "x_bound": x_bound, "y_bound": y_bound,
                         "categories": categories, "poses": poses, "crop": crop, "split": split,
                         "missing": missing[name],
                         "forecast": methods[name]}
    return results


def report(results: dict[str, dict]) -> str:
    """The table of ``evaluate_bev``'s results: GMO IoU, VPQ, SQ, RQ (percent)."""
    first = next(iter(results.values()))
    width = max(12, *(len(name) for name in results))
    crop = "" if first["crop"] is None else f", cells within +-{first['crop']:g} m"
    heading = (f"PowerBEV's BEV task ({first['frames']}, categories {first['categories']}, poses {first['poses']}"
               f"{crop}), {first['sequences']} sequences of {first['split'] or 'all splits'}")
    header = f"{'method':<{width}} | {'IoU':>7} {'VPQ':>7} {'SQ':>7} {'RQ':>7} | grid"
    lines = [heading, header, "-" * len(header)]
    for name, r in results.items():
        lines.append(f"{name:<{width}} | {r['IoU']['GMO']:7.2f} {r['VPQ']:7.2f} {r['SQ']:7.2f} {r['RQ']:7.2f} | "
                     f"x {r['x_bound']} y {r['y_bound']}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """``cam4docc eval --protocol bev`` (``engine.eval_cli``)."""
    from cam4docc.engine.eval_cli import named_predictions
    from cam4docc.errors import UserError
    from cam4docc.io.atomic import atomic_write_json
    from cam4docc.io.build_check import check_complete_build
    from cam4docc.io.paths import check_writable

    if not args.pred:
        raise UserError("--protocol bev: give the prediction folders (--pred [NAME=]DIR) of PowerBEV checkpoints")
    check_complete_build(args.data, allow_partial=args.allow_partial)
    if args.json:
        check_writable(args.json, "--json")
    named = named_predictions(args.pred)
    methods = named if named is not None else {"forecast": args.pred[0]}
    try:
        results = evaluate_bev(args.data, methods, None if args.split == "all" else args.split, args.bev_categories,
                               args.bev_poses, args.allow_missing, not args.no_progress, args.bev_crop)
    except ValueError as error:  # (LabelFormatError names the file)
        raise UserError(str(error)) from error
    print(report(results))
    if args.json:
        config = {"protocol": "bev", "data": str(args.data), "split": args.split, "methods": methods,
                  "categories": args.bev_categories, "poses": args.bev_poses, "crop": args.bev_crop,
                  "allow_missing": args.allow_missing}
        atomic_write_json(args.json, {"config": config, "methods": results})
        print(f"wrote {args.json}")
    return 0
