"""``cam4docc``: one command with sub-commands.

Each sub-command lives in its own module, which defines ``add_arguments(parser)``,
``run(args) -> int`` and ``EXAMPLE`` (shown by its ``--help``), following the conventions of
``cam4docc.arguments``; modules are imported only when their command runs, so
``cam4docc --help`` stays fast. Errors that are the user's (bad input, missing files) are
raised as ``UserError`` (or the package's format/config errors) and printed as one line.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from cam4docc.arguments import check_overrides
from cam4docc.errors import Interrupted, UserError, one_line_message, write_error_message

#: name -> (module, one-line help). Order is the order of ``--help``.
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("cam4docc.synthetic.cli", "write a synthetic world in the exact nuScenes (or Lyft) format"),
    "build": ("cam4docc.builder.cli", "build Cam4DOcc labels (GMO/GSO voxels, instances, flow) from a dataset"),
    "train": ("cam4docc.engine.train", "train OCFNet or a baseline (Lightning: DDP, mixed precision, --resume); "
              "--protocol occ3d: the Occ3D camera track"),
    "predict": ("cam4docc.engine.predict", "forecast occupancy, flow and instances with a checkpoint; "
                "--protocol occ3d: the Occ3D camera track's forecasts"),
    "eval": ("cam4docc.engine.eval_cli", "score forecasts: IoU_c, IoU_f, IoU~_f, per-horizon IoU, VPQ"),
    "ocfnet-star": ("cam4docc.instances.ocfnet_star", "OCFNet occupancy with PowerBEV-3D flow (OCFNet*), instances"),
    "viz": ("cam4docc.viz.cli", "draw BEV / 3D pictures and GIFs of labels and forecasts"),
    "demo": ("cam4docc.demo.cli", "the whole benchmark end to end on a synthetic world, with its tables"),
    "profile": ("cam4docc.engine.profile", "count a preset's parameters and FLOPs (vs the paper); time a step"),
    "convert-checkpoint": ("cam4docc.engine.convert", "a reference (haomo-ai/Cam4DOcc) checkpoint -> ours"),
}
#: (command, protocol) -> the module that runs the command for ``--protocol`` (its own arguments
#: declare ``--protocol``); the other protocols' commands are the modules of ``COMMANDS``.
PROTOCOL_COMMANDS: dict[tuple[str, str], str] = {
    ("train", "occ3d"): "cam4docc.engine.train_occ3d_camera",
    ("predict", "occ3d"): "cam4docc.engine.predict_occ3d_camera",
}


def _protocol(argv: list[str]) -> str | None:
    """The value of ``--protocol`` in ``argv`` (``--protocol X`` or ``--protocol=X``), None without one."""
    for index, item in enumerate(argv):
        if item == "--protocol" and index + 1 < len(argv):
            return argv[index + 1]
        if item.startswith("--protocol="):
            return item.partition("=")[2]
    return None


def _user_errors() -> tuple[type[BaseException], ...]:
    from cam4docc.config import ConfigError
    from cam4docc.geometry import GeometryError
    from cam4docc.io.labels import LabelFormatError

    # PermissionError & co. name their file: "[Errno 13] Permission denied: 'out/index.json'"
    return (UserError, ConfigError, GeometryError, LabelFormatError, FileNotFoundError, FileExistsError,
            PermissionError, IsADirectoryError, NotADirectoryError)


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The parser; only the module of the command named in ``argv`` is imported."""
    parser = argparse.ArgumentParser(
        prog="cam4docc", description="Cam4DOcc: camera-only 4D occupancy forecasting benchmark and toolkit."
    )
    from cam4docc import __version__

    parser.add_argument("--version", action="version", version=f"cam4docc {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = next((a for a in argv if a in COMMANDS), None)
    for name, (module_name, help_text) in COMMANDS.items():
        if name == chosen:
            module_name = PROTOCOL_COMMANDS.get((name, _protocol(argv)), module_name)
        sub = subparsers.add_parser(name, help=help_text, description=help_text,
                                    formatter_class=argparse.RawDescriptionHelpFormatter)
        sub.set_defaults(_module=module_name)
        sub.add_argument("--debug", action="store_true", help="show full tracebacks (with their causes) on errors")
        if name == chosen:
            module = importlib.import_module(module_name)
            module.add_arguments(sub)
            sub.epilog = "example:\n  " + module.EXAMPLE
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args, extra = parser.parse_known_args(argv)
    # argparse takes one run of positionals; overrides may also sit between options
    if extra and hasattr(args, "override_sections") and not any(e.startswith("-") for e in extra):
        args.overrides = [*args.overrides, *extra]
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if not args.command:
        parser.print_help()
        return 0
    module = importlib.import_module(args._module)
    try:
        check_overrides(getattr(args, "overrides", []), getattr(args, "override_sections", ()))
        return int(module.run(args) or 0)
    except BrokenPipeError:
        # Output piped into `head` and closed early: not an error of ours; silence the flush.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except Interrupted as stop:  # a signal, after the command saved its work (train: its checkpoint)
        print(f"cam4docc {args.command}: {stop.message}", file=sys.stderr)
        return stop.exit_status
    except KeyboardInterrupt:
        print("cam4docc: interrupted", file=sys.stderr)
        return 130
    except _user_errors() as error:
        return _report(args, error)
    except OSError as error:
        if write_error_message(error) is None:  # not a full disk, a quota or permissions: a fault to show whole
            raise
        return _report(args, error)


def _report(args: argparse.Namespace, error: BaseException) -> int:
    """Print a user's error as one line (``--debug``: raise it, with its traceback); exit status 2."""
    if getattr(args, "debug", False):
        raise error
    out = getattr(args, "out", None)
    print(f"cam4docc {args.command}: error: {one_line_message(error, str(out) if out else None)}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
