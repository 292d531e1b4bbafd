"""``cam4docc viz``: pictures of ground truth (and a forecast) for sequences of a built root.

    cam4docc viz --data BUILT [--pred PRED] --sequence ID [--sequence ID2 ...] [--task 1] [--out DIR] [--gif]

Writes per sequence the figure PNG (cameras, BEV and 3D views of t = 1..Nf, dark to light,
red motion arrows), raw one-pixel-per-voxel BEV PNGs, optionally a GIF; and into DIR the
resolved settings (``viz_config.yaml``) and a JSON list of what was written (``viz.json``).

With ``--html OUT.html`` it writes instead one self-contained page, the interactive 4D viewer
of the sequences (``cam4docc.viz.html``; docs/viz.md); with ``--rerun OUT.rrd`` a Rerun recording
(``cam4docc.viz.rrd``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tqdm import tqdm

from cam4docc.arguments import add_data, add_overrides
from cam4docc.errors import UserError

EXAMPLE = "cam4docc viz --data built --pred pred --sequence scene-0003_0004 --task 1 --gif --out viz"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = _defaults()
    add_data(parser)
    parser.add_argument("--pred", help="forecast folder (cam4docc predict output) to show beside the ground truth")
    parser.add_argument("--sequence", action="append", required=True, metavar="ID",
                        help="sequence id to draw (repeat for several)")
    parser.add_argument("--task", type=int, default=defaults.task, choices=(1, 2, 3, 4),
                        help="task whose labels are drawn (default 1; 2-4 need fine labels)")
    parser.add_argument("--out", default="viz", help="output folder (default: ./viz)")
    parser.add_argument("--gif", action="store_true", help="also write an animated GIF of t = 0..Nf")
    parser.add_argument("--html", metavar="OUT.html",
                        help="write the interactive 4D viewer of the sequences to this one file instead of pictures")
    parser.add_argument("--rerun", metavar="OUT.rrd",
                        help="write the sequences as a Rerun recording instead of pictures (needs the rerun extra)")
    parser.add_argument("--no-cameras", action="store_true", help="leave the camera images out")
    parser.add_argument("--bev-range", type=float, default=defaults.bev_range, metavar="M",
                        help=f"BEV half-width in metres (default {defaults.bev_range})")
    parser.add_argument("--crop-3d", type=float, default=defaults.crop_3d, metavar="M",
                        help=f"3D view half-width in metres (default {defaults.crop_3d})")
    parser.add_argument("--min-motion", type=float, default=defaults.min_motion, metavar="M",
                        help=f"metres per frame below which an object gets no arrow (default {defaults.min_motion})")
    parser.add_argument("--dpi", type=int, default=defaults.dpi)
    add_overrides(parser, ("viz",), "viz.max_points_3d=2000 viz.gif_seconds_per_frame=1.0")


def _defaults():
    from cam4docc.viz.figure import VizConfig

    return VizConfig()


def run(args: argparse.Namespace) -> int:
    from cam4docc.config import from_dict, merge_dicts, parse_overrides, save_config, to_dict
    from cam4docc.io.atomic import atomic_write_json
    from cam4docc.viz import VizConfig, render_sequence

    if args.bev_range <= 0 or args.crop_3d <= 0 or args.dpi <= 0:
        raise UserError("--bev-range, --crop-3d and --dpi must be positive")
    if args.pred is not None and not Path(args.pred).is_dir():
        raise UserError(f"--pred {args.pred}: not a folder")
    if args.html or args.rerun:
        return _write_interactive(args)
    flags = dict(task=args.task, bev_range=args.bev_range, crop_3d=args.crop_3d, min_motion=args.min_motion,
                 dpi=args.dpi, cameras=not args.no_cameras, gif=args.gif)
    try:  # the flags, then any VizConfig field as viz.KEY=VALUE
        config = from_dict(VizConfig, merge_dicts(to_dict(VizConfig(**flags)), parse_overrides(args.overrides)
                                                  .get("viz", {})), "viz.")
    except ValueError as error:
        raise UserError(str(error)) from error
    out = Path(args.out)
    written = {}
    for sequence_id in tqdm(args.sequence, desc="viz", unit="seq", disable=len(args.sequence) < 2):
        written[sequence_id] = render_sequence(args.data, sequence_id, out, pred_dir=args.pred, config=config)
    save_config(config, out / "viz_config.yaml")
    result = {"data": str(args.data), "pred": args.pred, "task": args.task, "files": written}
    atomic_write_json(out / "viz.json", result)
    for files in written.values():
        for path in files.values():
            print(path)
    return 0


def _write_interactive(args: argparse.Namespace) -> int:
    """``--html`` / ``--rerun``: the viewer page / the Rerun recording of every ``--sequence``, beside
    the ``--pred`` forecast when given."""
    from cam4docc.viz.html import ViewerConfig, write_html

    config = ViewerConfig(task=args.task, min_motion=args.min_motion, cameras=not args.no_cameras)
    forecasts = {Path(args.pred).name: args.pred} if args.pred else {}
    if args.html:
        print(write_html(args.data, args.sequence, args.html, forecasts=forecasts, config=config))
    if args.rerun:
        from importlib.util import find_spec

        from cam4docc.viz.rrd import write_rrd

        if find_spec("rerun") is None:
            raise UserError("--rerun needs rerun-sdk: pip install -e '.[rerun]'")
        print(write_rrd(args.data, args.sequence, args.rerun, forecasts=forecasts, config=config))
    return 0
