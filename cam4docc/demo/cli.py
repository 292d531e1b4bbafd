"""``cam4docc demo``: the command line of ``run_demo``."""

from __future__ import annotations

import argparse

from cam4docc.arguments import add_overrides
from cam4docc.config import from_dict, merge_dicts, parse_overrides, to_dict
from cam4docc.demo.config import DemoConfig
from cam4docc.demo.methods import BUILTIN_METHODS
from cam4docc.errors import UserError
from cam4docc.tasks import TASK_IDS

EXAMPLE = "cam4docc demo --out demo --minutes 15 --methods ocfnet-dagger powerbev3d static-world spc"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = DemoConfig()
    parser.add_argument("--out", default=d.out, help=f"output folder (default: ./{d.out})")
    parser.add_argument("--minutes", type=float, default=d.minutes, help=f"wall-clock budget (default {d.minutes:g})")
    parser.add_argument("--scenes", type=int, default=d.scenes, help=f"synthetic scenes (default {d.scenes}; 20%% val)")
    parser.add_argument("--frames", type=int, default=d.frames_per_scene,
                        help=f"key frames per scene (default {d.frames_per_scene}; a sequence needs 7)")
    parser.add_argument("--image-size", type=int, nargs=2, default=list(d.image_size), metavar=("H", "W"))
    parser.add_argument("--tasks", type=int, nargs="+", default=list(d.tasks), choices=TASK_IDS)
    parser.add_argument("--methods", nargs="+", default=list(d.method_keys), metavar="KEY",
                        choices=[m.key for m in BUILTIN_METHODS],
                        help=f"built-in methods to train (default: {' '.join(d.method_keys)}; also: spc)")
    parser.add_argument("--method", action="append", default=[], metavar="NAME=PRESET",
                        help="train this preset instead of the built-in methods (repeatable)")
    parser.add_argument("--no-reference", action="store_true", help="skip the static-oracle / constant-velocity rows")
    parser.add_argument("--no-occ3d", action="store_true", help="skip the Occ3D protocol section (docs/occ3d.md)")
    parser.add_argument("--train-per-task", action="store_true", help="one model per task (default: per label kind)")
    parser.add_argument("--max-steps", type=int, default=None, help="cap optimiser steps per training")
    parser.add_argument("--figures", type=int, default=d.figures, help=f"sequences to draw (default {d.figures})")
    parser.add_argument("--workers", type=int, default=d.workers, help=f"processes (default {d.workers})")
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--threads", type=int, default=d.threads,
                        help="torch threads of the main process (default 0: the faster of 1 and one per core, "
                        "measured at the start under the load present)")
    parser.add_argument("--grid-half-width", type=float, default=d.grid_half_width, metavar="M",
                        help=f"label grid x, y in [-M, M) metres (default {d.grid_half_width}; smaller is faster)")
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier demo in --out")
    add_overrides(parser, ("demo",), "demo.predict_seconds_per_sequence=2.0")


def demo_config(args: argparse.Namespace) -> DemoConfig:
    """The ``DemoConfig`` of the command line; a UserError names a bad value."""
    methods = []
    for item in args.method:
        name, sep, preset = item.partition("=")
        if not sep or not name.strip() or not preset.strip():
            raise UserError(f"--method {item!r}: expected NAME=PRESET, e.g. 'OCFNet (tiny)=tiny'")
        methods.append((name.strip(), preset.strip()))
    if args.minutes <= 0 or args.scenes < 2 or args.frames < 7 or args.workers < 1 or args.figures < 0 \
            or args.threads < 0:
        raise UserError("need --minutes > 0, --scenes >= 2 (train and val), --frames >= 7, --workers >= 1, "
                        "--figures >= 0, --threads >= 0")
    flags = DemoConfig(
        out=args.out, minutes=args.minutes, seed=args.seed, scenes=args.scenes, frames_per_scene=args.frames,
        image_size=tuple(args.image_size), tasks=tuple(sorted(set(args.tasks))), methods=tuple(methods),
        method_keys=tuple(dict.fromkeys(args.methods)),
        references=not args.no_reference, occ3d=not args.no_occ3d, train_per_task=args.train_per_task,
        max_steps=args.max_steps,
        figures=args.figures, workers=args.workers, grid_half_width=args.grid_half_width, threads=args.threads,
    )
    try:  # the flags, then any DemoConfig field as demo.KEY=VALUE
        return from_dict(DemoConfig, merge_dicts(to_dict(flags), parse_overrides(args.overrides).get("demo", {})),
                         "demo.")
    except ValueError as error:
        raise UserError(str(error)) from error


def run(args: argparse.Namespace) -> int:
    from cam4docc.demo.pipeline import run_demo

    run_demo(demo_config(args), overwrite=args.overwrite)
    return 0
