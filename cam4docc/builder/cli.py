"""``cam4docc build``: build Cam4DOcc labels from nuScenes (+ nuScenes-Occupancy) or Lyft."""

from __future__ import annotations

import argparse
import json

from cam4docc.arguments import add_override_renames, add_overrides
from cam4docc.errors import UserError
from cam4docc.sources.base import SOURCES

EXAMPLE = ("cam4docc build --dataroot /data/nuscenes --version v1.0-trainval --occ-root /data/nuScenes-Occupancy "
           "--out /data/cam4docc --workers 8 build.box_mode=hull")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataroot", required=True, help="dataset root (holds samples/, sweeps/, VERSION/)")
    parser.add_argument("--version", required=True, help="dataset version folder, e.g. v1.0-trainval")
    parser.add_argument("--occ-root", default=None, help="nuScenes-Occupancy root (scene_<token>/occupancy/*.npy); "
                        "without it only inflated-GMO labels (task 1) are built")
    parser.add_argument("--out", required=True, help="output folder of the built labels")
    parser.add_argument("--source", default="nuscenes", choices=tuple(SOURCES), help="dataset source")
    parser.add_argument("--protocol", default="cam4docc", choices=("cam4docc", "occ3d"),
                        help="cam4docc: the paper's labels; occ3d: Occ3D-nuScenes windows for OccWorld's "
                        "protocol (labels from --occ3d-root; options occ3d.KEY=VALUE; docs/occ3d.md)")
    parser.add_argument("--occ3d-root", default=None, help="Occ3D-nuScenes gts/ folder (default DATAROOT/gts)")
    parser.add_argument("--workers", type=int, default=1, help="parallel worker processes (over scenes)")
    parser.add_argument("--shard", default="0/1", help="build only part i of n (i/n, 0-based) of the scenes")
    parser.add_argument("--skip-bad", action="store_true",
                        help="skip sequences with bad input (listed in the summary) instead of stopping")
    parser.add_argument("--config", default=None, help="YAML file with a `build:` section (BuildConfig) and, for "
                        "--source lyft, a `lyft:` section (LyftOptions, docs/lyft.md)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    # a source's named options are the section of its name (sources.base.SOURCES)
    add_overrides(parser, ("build", "occ3d", *SOURCES), "build.range_rule=frame lyft.visibility=lidar_points")
    add_override_renames(parser, ("--set",), "build.box_mode=hull")


def run(args: argparse.Namespace) -> int:
    from cam4docc.builder.config import BuildConfig
    from cam4docc.builder.runner import BuildError, run_build
    from cam4docc.builder.sequences import parse_shard
    from cam4docc.config import load_section
    from cam4docc.sources import SourceError, open_source, source_options

    if args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    if args.protocol == "occ3d":
        from cam4docc.builder.occ3d_build import run_from_arguments

        return run_from_arguments(args)
    try:
        shard = parse_shard(args.shard)
        config = load_section(BuildConfig, args.config, "build", args.overrides)
    except ValueError as error:
        raise UserError(str(error)) from error
    try:
        options = source_options(args.source, args.config, args.overrides)
        source = open_source(args.source, args.dataroot, args.version, args.occ_root, options)
        summary = run_build(source, args.out, config, workers=args.workers, shard=shard,
                            skip_bad=args.skip_bad, progress=not args.no_progress)
    except (SourceError, BuildError) as error:
        raise UserError(str(error)) from error
    brief = {k: summary[k] for k in ("sequences", "sequences_written", "sequences_existing", "sequences_skipped",
                                    "instances", "seconds", "sequences_per_second")}
    print(json.dumps(brief))
    for item in summary["skipped"]:
        print(f"skipped {item['scene']} ({item['sequences']} sequences): {item['reason']}")
    return 0
