"""``cam4docc eval --protocol occ3d``: score forecasts of a built Occ3D root with OccWorld's metric
(``metrics.occ3d``), one table row per method, the result and its config as JSON.

Methods are stored forecasts (``--pred [NAME=]DIR`` of ``<sequence_id>.npz``, ``io.occ3d.write_forecast``)
and reference forecasts formed on the fly (``--reference copy-present``, ``models.baselines.occ3d_references``).
Every method is scored on the same windows of one split, in each future frame's own ego frame.
"""

from __future__ import annotations

import argparse
from typing import Any

from tqdm import tqdm

from cam4docc import occ3d
from cam4docc.metrics.occ3d import CLASS_MEANS, MASKS, Occ3DForecastIoU

EXAMPLE = ("cam4docc eval --protocol occ3d --data built_occ3d --reference copy-present --pred mine=forecasts "
           "--occ3d-mask camera --json result.json")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The Occ3D options of ``cam4docc eval`` (used with ``--protocol occ3d``)."""
    from cam4docc.models.baselines.occ3d_references import REFERENCES

    group = parser.add_argument_group("Occ3D protocol (--protocol occ3d, docs/occ3d.md)")
    group.add_argument("--reference", action="append", default=[], choices=tuple(REFERENCES),
                       help="also score a reference forecast: " + "; ".join(f"{k}: {v}" for k, v in REFERENCES.items()))
    group.add_argument("--occ3d-mask", default="none", choices=tuple(MASKS),
                       help="voxels scored: " + "; ".join(f"{k}: {v}" for k, v in MASKS.items()))
    group.add_argument("--class-mean", default="occworld", choices=tuple(CLASS_MEANS),
                       help="mIoU over classes: " + "; ".join(f"{k}: {v}" for k, v in CLASS_MEANS.items()))


def evaluate_occ3d(root, methods: dict[str, str], split: str | None = "val", mask: str = "none",
                   class_mean: str = "occworld", allow_missing: bool = False, progress: bool = True) -> dict[str, Any]:
    """Score ``methods`` ({name: forecast folder, or ``@<reference>``}) on the windows of ``split``
    (None: all) of the built root ``root`` (a path or ``Occ3DRoot``). Returns {name: result}
    (``Occ3DForecastIoU.compute``, with ``missing``: windows without a forecast, scored as all free)."""
    import numpy as np

    from cam4docc.io.occ3d import forecast_path, read_forecast
    from cam4docc.io.occ3d_root import Occ3DRoot
    from cam4docc.models.baselines.occ3d_references import reference_forecast

    root = root if isinstance(root, Occ3DRoot) else Occ3DRoot(root)
    sequences = root.sequences(split)
    if not sequences:
        raise ValueError(f"{root.root}: no windows in split {split!r}")
    metrics = {name: Occ3DForecastIoU(root.num_future, class_mean=class_mean, mask=mask) for name in methods}
    missing = dict.fromkeys(methods, 0)
    for sid in tqdm(sequences, desc="eval occ3d", unit="window", disable=not progress):
        truth = root.future(sid)
        scored = {"none": None, "camera": truth.mask_camera, "lidar": truth.mask_lidar}[mask]
        for name, where in methods.items():
            if where.startswith("@"):
                forecast = reference_forecast(root, sid, where[1:])
            else:
                path = forecast_path(where, sid)
                if not path.exists() and allow_missing:
                    missing[name] += 1
                    forecast = np.full_like(truth.semantics, occ3d.FREE)
                else:
                    forecast = read_forecast(path, root.num_future)
            metrics[name].update(truth.semantics, forecast, scored)
    return {name: {**metric.compute(), "split": split, "windows_mode": root.windows_mode, "missing": missing[name],
                   "forecast": methods[name]} for name, metric in metrics.items()}


def report(results: dict[str, dict]) -> str:
    """The table of ``evaluate_occ3d``'s results: mIoU and IoU at 1 / 2 / 3 s and their mean."""
    first = next(iter(results.values()))
    keys = [occ3d.horizon_key(s) for s in occ3d.REPORTED_STEPS.values() if occ3d.horizon_key(s) in first["mIoU"]]
    keys.append("mean")
    width = max(12, *(len(name) for name in results))
    heading = (f"Occ3D-nuScenes forecasting, OccWorld's metric (mask {first['mask']}, class mean "
               f"{first['class_mean']}), {first['windows']} windows of {first['split'] or 'all splits'}")
    header = f"{'method':<{width}} | " + " ".join(f"{'mIoU ' + k:>9}" for k in keys) + " | " + " ".join(
        f"{'IoU ' + k:>9}" for k in keys)
    lines = [heading, header, "-" * len(header)]
    for name, result in results.items():
        cells = [" ".join(_cell(result[metric][k]) for k in keys) for metric in ("mIoU", "IoU")]
        lines.append(f"{name:<{width}} | {cells[0]} | {cells[1]}")
    return "\n".join(lines)


def _cell(value) -> str:
    return f"{'-':>9}" if value is None else f"{value:9.2f}"


def run(args: argparse.Namespace) -> int:
    """``cam4docc eval --protocol occ3d`` (``engine.eval_cli``)."""
    from cam4docc.engine.eval_cli import named_predictions
    from cam4docc.errors import UserError
    from cam4docc.io.atomic import atomic_write_json
    from cam4docc.io.paths import check_writable

    if args.json:
        check_writable(args.json, "--json")
    methods: dict[str, str] = {}
    if args.pred:
        named = named_predictions(args.pred)
        methods.update(named if named is not None else {"forecast": args.pred[0]})
    for reference in args.reference:
        methods[reference] = f"@{reference}"
    if not methods:
        raise UserError("--protocol occ3d: give forecasts (--pred [NAME=]DIR) or a --reference to score")
    try:
        results = evaluate_occ3d(args.data, methods, None if args.split == "all" else args.split, args.occ3d_mask,
                                 args.class_mean, args.allow_missing, not args.no_progress)
    except ValueError as error:  # (Occ3DFormatError names the file)
        raise UserError(str(error)) from error
    print(report(results))
    if args.json:
        config = {"protocol": "occ3d", "data": str(args.data), "split": args.split, "mask": args.occ3d_mask,
                  "class_mean": args.class_mean, "methods": methods, "allow_missing": args.allow_missing}
        atomic_write_json(args.json, {"config": config, "methods": results})
        print(f"wrote {args.json}")
    return 0
