"""``cam4docc synth``: write a synthetic world in the exact nuScenes (or Lyft) format."""

from __future__ import annotations

import argparse
import json
import os

from cam4docc.arguments import add_override_renames, add_overrides
from cam4docc.config import parse_overrides

EXAMPLE = "cam4docc synth --out world --scenes 6 world.num_pedestrians=5"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder (the dataroot); must be empty or absent")
    parser.add_argument("--preset", default="mini", choices=["mini", "full"],
                        help="mini: 4 scenes x 12 key frames, small images; full: nuScenes-like density, 1600 x 900")
    parser.add_argument("--seed", type=int, default=0, help="random seed (the output is deterministic for a seed)")
    parser.add_argument("--scenes", type=int, default=None, help="number of scenes (default: the preset's)")
    parser.add_argument("--frames", type=int, default=None, help="key frames per scene (default: the preset's)")
    parser.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=None, help="image size")
    parser.add_argument("--version", dest="dataset_version", default=None,
                        help="nuScenes version folder (default v1.0-mini for mini, v1.0-trainval for full)")
    parser.add_argument("--format", default="nuscenes", choices=["nuscenes", "lyft"], help="dataset format")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                        help="processes rendering scenes in parallel (default: up to 2)")
    parser.add_argument("--overwrite", action="store_true", help="replace a synthetic world already in --out")
    parser.add_argument("--occ3d", action="store_true",
                        help="also write Occ3D-nuScenes labels: gts/<scene>/<sample token>/labels.npz (docs/occ3d.md)")
    add_overrides(parser, ("world",), "world.num_pedestrians=5 world.constant_velocity=true")
    add_override_renames(parser, ("--option",), "world.num_pedestrians=5")


def run(args: argparse.Namespace) -> int:
    from cam4docc.errors import UserError

    try:
        options = parse_overrides(args.overrides).get("world", {})
    except ValueError as error:
        raise UserError(str(error)) from error
    if args.frames is not None:
        options["frames_per_scene"] = args.frames
    if args.image_size is not None:
        options["image_size"] = tuple(args.image_size)
    if args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    if args.occ3d and args.format == "lyft":
        raise UserError("--occ3d: Occ3D-nuScenes labels are written for the nuScenes format only")
    try:
        if args.format == "lyft":
            from cam4docc.synthetic.lyft import generate_lyft

            info = generate_lyft(args.out, preset=args.preset, seed=args.seed, num_scenes=args.scenes,
                                 overwrite=args.overwrite, version=args.dataset_version, workers=args.workers,
                                 **options)
        else:
            from cam4docc.synthetic import generate

            info = generate(args.out, preset=args.preset, seed=args.seed, num_scenes=args.scenes,
                            overwrite=args.overwrite, version=args.dataset_version, workers=args.workers, **options)
    except (ValueError, TypeError) as error:
        raise UserError(str(error)) from error
    except OSError as error:  # unwritable folder, disk full, ...: one line, not a traceback
        raise UserError(str(error)) from error
    result = json.loads((info.dataroot / "synth_result.json").read_text())
    if args.occ3d:
        from cam4docc.synthetic.occ3d_format import write_occ3d_tree

        occ = write_occ3d_tree(info.dataroot, info.version)
        print(f"wrote Occ3D labels of {occ['key_frames']} key frames to {info.dataroot / 'gts'}")
    where = (f"Lyft layout, tables in {info.version}/ (cam4docc build --source lyft --version {info.version})"
             if args.format == "lyft" else f"splits: {info.version}/splits.json")
    print(f"wrote {result['scenes']} scenes, {result['key_frames']} key frames ({info.version}) to {info.dataroot} "
          f"in {result['seconds']:.1f} s; {where}")
    return 0
