"""The benchmarks' shared convention.

Every ``benchmarks/bench_*.py`` accepts ``--json FILE`` (all figures, machine-readable) and
prints its headline figure as its LAST line, ``name: value unit``. Use::

    parser = make_parser(__doc__)
    parser.add_argument(...)
    args = parser.parse_args()
    ...
    report("synth_seconds_per_key_frame", 1.23, "s", {"scenes": 1, ...}, args.json)
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path
from typing import Any


def make_parser(description: str | None) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with the shared ``--json FILE`` option."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", metavar="FILE", help="also write every figure to this JSON file")
    return parser


def report(name: str, value: float, unit: str, figures: dict[str, Any] | None = None,
           json_path: str | Path | None = None) -> None:
    """Print ``figures`` (one ``key: value`` line each), then the headline ``name: value unit``
    as the last line; with ``json_path``, write all of it (and the machine) to that file."""
    figures = dict(figures or {})
    for key, figure in figures.items():
        print(f"{key}: {figure}")
    if json_path:
        from cam4docc.io.atomic import atomic_write_json

        atomic_write_json(json_path, {"headline": {"name": name, "value": value, "unit": unit}, "figures": figures,
                                      "machine": {"python": sys.version.split()[0], "platform": platform.platform(),
                                                  "processor": platform.processor()}})
    sys.stdout.flush()
    print(f"{name}: {value} {unit}".rstrip())


def portable_command(script: str, argv: list[str]) -> str:
    """The command line ``python benchmarks/SCRIPT ARGV`` as a provenance records it: absolute
    paths of this machine reduced to their last part (``--out /tmp/x/bf`` -> ``--out bf``,
    ``data.dataroot=/data/w`` -> ``data.dataroot=w``), so no machine's folders are shipped."""
    def portable(token: str) -> str:
        key, sep, value = token.partition("=") if "=" in token and not token.startswith("-") else ("", "", token)
        return f"{key}{sep}{Path(value).name}" if Path(value).is_absolute() else token

    return " ".join(["python", f"benchmarks/{Path(script).name}", *(portable(t) for t in argv)])


def load_json(path: str | Path) -> dict[str, Any]:
    """Read a file written by ``report``."""
    return json.loads(Path(path).read_text())
