"""``cam4docc eval``: score stored forecasts against a built root and print the paper's tables."""

from __future__ import annotations

import argparse
import os

from cam4docc.arguments import add_data, add_overrides
from cam4docc.config import from_dict, merge_dicts, parse_overrides, to_dict
from cam4docc.engine.evaluate import EvalConfig, EvaluationError, evaluate, evaluate_methods
from cam4docc.errors import UserError
from cam4docc.io.atomic import atomic_write_json
from cam4docc.metrics import NORMALISATIONS
from cam4docc.metrics.counts import IOU_F_MODES
from cam4docc.tasks import TASK_IDS

EXAMPLE = "cam4docc eval --data built --pred pred --task 1 --split val --vpq --json result.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_data(parser, help="built label root (cam4docc build output, with index.json)")
    parser.add_argument(
        "--pred", action="append", metavar="[NAME=]DIR",
        help="folder of <sequence_id>.npz forecasts (cam4docc.io.write_prediction); repeat as NAME=DIR "
        "to print one row per method (e.g. --pred PowerBEV-3D=p1 --pred OCFNet*=p2 --vpq)",
    )
    parser.add_argument("--task", type=int, choices=TASK_IDS, help="evaluation task (paper: 1-4; required but with "
                        "--protocol occ3d or bev)")
    parser.add_argument("--protocol", default="cam4docc", choices=("cam4docc", "occ3d", "bev"),
                        help="cam4docc: the paper's tasks (default); occ3d: Occ3D-nuScenes forecasting with "
                        "OccWorld's metric on a root of cam4docc build --protocol occ3d (docs/occ3d.md); bev: "
                        "PowerBEV's own BEV task (its IoU and VPQ) on the BEV forecasts of PowerBEV checkpoints")
    parser.add_argument("--split", default="val",
                        help="split of the built root to score, or 'all' (default: val, as cam4docc predict)")
    parser.add_argument("--iou-f", default="mean", choices=IOU_F_MODES,
                        help="IoU_f: mean of the per-step IoUs (the paper's formula, default) or pooled over "
                        "every future frame (the reference code's)")
    parser.add_argument("--vpq", action="store_true", help="also compute 3D VPQ (predictions must store instance ids)")
    parser.add_argument(
        "--vpq-threshold", type=float, default=0.2, help="IoU above which a match is a TP (default 0.2)"
    )
    parser.add_argument(
        "--vpq-normalisation",
        default="mean",
        choices=tuple(NORMALISATIONS),
        help="how per-step VPQ_t combine: " + "; ".join(f"{k}: {v}" for k, v in NORMALISATIONS.items()),
    )
    parser.add_argument(
        "--vpq-consistency",
        default="gt",
        choices=("gt", "both"),
        help="gt: a GT instance must keep its predicted id (FIERY); both: also a predicted id its GT instance",
    )
    parser.add_argument("--allow-missing", action="store_true", help="count sequences without a prediction as empty")
    parser.add_argument("--json", default=None, metavar="FILE", help="write the result (percent) and its config here")
    parser.add_argument("--workers", type=int, default=1, help="processes scoring sequences in parallel (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--allow-partial", action="store_true",
                        help="accept a built root whose build did not finish or skipped sequences")
    add_overrides(parser, ("eval",), "eval.iou_threshold=0.5")
    from cam4docc.engine import eval_occ3d

    eval_occ3d.add_arguments(parser)
    from cam4docc.engine import eval_bev

    eval_bev.add_arguments(parser)


def named_predictions(values: list[str]) -> dict[str, str] | None:
    """``--pred`` values -> {method: folder} when given as NAME=DIR (a value that is an
    existing folder is a folder, even with '=' in it), None for one plain folder."""
    values = [values] if isinstance(values, (str, os.PathLike)) else list(values)
    if len(values) == 1 and ("=" not in values[0] or os.path.isdir(values[0])):
        return None
    named: dict[str, str] = {}
    for value in values:
        name, sep, folder = value.partition("=")
        if not sep or not name or not folder or os.path.isdir(value):
            raise UserError(f"--pred {value!r}: with several --pred, give each as NAME=DIR")
        if name in named:
            raise UserError(f"--pred: method {name!r} is given twice")
        named[name] = folder
    return named


def eval_config(args: argparse.Namespace) -> EvalConfig:
    """The ``EvalConfig`` of the command line (``--split all``: every split), then any of its
    fields as ``eval.KEY=VALUE``."""
    try:
        flags = EvalConfig(
            task=args.task, split=None if args.split == "all" else args.split, vpq=args.vpq,
            iou_threshold=args.vpq_threshold, vpq_normalisation=args.vpq_normalisation,
            vpq_consistency=args.vpq_consistency, iou_f=args.iou_f, allow_missing=args.allow_missing,
            workers=args.workers, progress=not args.no_progress,
        )
        overrides = parse_overrides(getattr(args, "overrides", [])).get("eval", {})
        return from_dict(EvalConfig, merge_dicts(to_dict(flags), overrides), "eval.") if overrides else flags
    except ValueError as error:
        raise UserError(str(error)) from error


def run(args: argparse.Namespace) -> int:
    from cam4docc.io.build_check import check_complete_build
    from cam4docc.io.paths import check_writable

    if args.protocol == "occ3d":
        from cam4docc.engine import eval_occ3d

        return eval_occ3d.run(args)
    if args.protocol == "bev":
        from cam4docc.engine import eval_bev

        return eval_bev.run(args)
    if args.task is None or not args.pred:
        raise UserError("--task and --pred are required (but with --protocol occ3d or bev)")
    check_complete_build(args.data, allow_partial=args.allow_partial)
    if args.json:
        check_writable(args.json, "--json")
    named = named_predictions(args.pred)
    if named is not None:
        return run_methods(args, named)
    try:
        result = evaluate(args.data, next(iter(args.pred)) if isinstance(args.pred, list) else args.pred,
                          eval_config(args))
    except EvaluationError as error:
        raise UserError(str(error)) from error
    from cam4docc.viz.tables import evaluation_report

    print(evaluation_report({"forecast": result}))
    if args.json:
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0


def run_methods(args: argparse.Namespace, named: dict[str, str]) -> int:
    """Several methods over the same ground truth: one table row per method."""
    try:
        results = evaluate_methods(args.data, named, eval_config(args))
    except EvaluationError as error:
        raise UserError(str(error)) from error
    from cam4docc.viz.tables import evaluation_report

    print(evaluation_report(results))
    if args.json:
        atomic_write_json(args.json, {"task": args.task, "methods": results})
        print(f"wrote {args.json}")
    return 0
