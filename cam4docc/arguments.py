"""Command-line conventions every sub-command shares (``cam4docc.cli`` applies them):

- overrides are positional ``section.key=value`` arguments (``build.box_mode=hull``,
  ``instances.min_mass=3``, ``model.voxel_channels=32``), checked against the command's sections;
- the built label root is ``--data``, a prediction folder ``--pred``, an experiment preset
  ``--config NAME`` (``cam4docc.config.resolve_config_path``);
- a flag that was renamed stops with one line naming the new spelling;
- each command module defines ``EXAMPLE``, shown at the end of its ``--help``.
"""

from __future__ import annotations

import argparse
from typing import Any, Sequence

from cam4docc.errors import UserError


def add_overrides(parser: argparse.ArgumentParser, sections: Sequence[str], example: str) -> None:
    """Positional ``section.key=value`` overrides (``args.overrides``); ``sections``: the
    top-level keys this command accepts (checked by ``check_overrides``)."""
    parser.add_argument("overrides", nargs="*", metavar="SECTION.KEY=VALUE",
                        help=f"config overrides, sections: {', '.join(sections)} (e.g. {example})")
    parser.set_defaults(override_sections=tuple(sections))


def check_overrides(overrides: Sequence[str], sections: Sequence[str]) -> None:
    """A UserError naming the first override that is not ``section.key=value`` of ``sections``."""
    for item in overrides:
        key, sep, _ = item.partition("=")
        if not sep or key.strip().split(".")[0] not in sections:
            raise UserError(f"{item!r}: expected an override SECTION.KEY=VALUE with SECTION one of "
                            f"{', '.join(sections)}")


def add_data(parser: argparse.ArgumentParser, help: str = "built root (cam4docc build)") -> None:
    """``--data`` (required): the built label root; the old ``--gt`` stops with a hint."""
    parser.add_argument("--data", required=True, help=help)
    add_renamed(parser, "--gt", "the built root is --data BUILT in every command")


class _Renamed(argparse.Action):
    """A removed flag: exits with one line that names its new spelling."""

    def __init__(self, option_strings: list[str], dest: str, hint: str = "", **kwargs: Any):
        super().__init__(option_strings, dest, nargs="*", help=argparse.SUPPRESS, **kwargs)
        self.hint = hint

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        parser.exit(2, f"{parser.prog}: error: {option_string} is gone: {self.hint}\n")


def add_renamed(parser: argparse.ArgumentParser, flag: str, hint: str) -> None:
    """Register ``flag`` (hidden from ``--help``) as renamed; ``hint`` says what to write instead."""
    parser.add_argument(flag, dest=f"renamed_{flag.strip('-').replace('-', '_')}", action=_Renamed, hint=hint,
                        default=argparse.SUPPRESS)


def add_override_renames(parser: argparse.ArgumentParser, flags: Sequence[str], example: str) -> None:
    """The old override flags of a command (``--set``, ``--option``, ``--instances``)."""
    for flag in flags:
        add_renamed(parser, flag, f"write overrides as positional SECTION.KEY=VALUE arguments, e.g. {example}")
