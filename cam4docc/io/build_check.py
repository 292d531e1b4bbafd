"""Is a built root complete? ``cam4docc build`` writes ``build_config.yaml`` when it starts and
``build_summary.json`` (one per shard: ``build_summary_shard{i}of{n}.json``) only when it ran to
the end; a build that stopped on an error leaves no summary, and one run with ``--skip-bad``
lists the sequences it could not build. A root written by other code (``io.write_sequence``,
no ``build_config.yaml``) is taken as it is."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from cam4docc.io.labels import LabelFormatError

SUMMARY = "build_summary.json"
_SHARD = re.compile(r"build_summary_shard(\d+)of(\d+)\.json")


def _failed(path: Path) -> int:
    """Sequences a summary lists as not built because their input was bad (``--skip-bad``)."""
    try:
        summary = json.loads(path.read_text())
        return sum(int(item.get("sequences", 0)) for item in summary.get("skipped", []) if "ids" in item)
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError, TypeError, ValueError) as error:
        raise LabelFormatError(f"{path}: broken build summary: {error}") from error


def check_complete_build(root: str | os.PathLike, allow_partial: bool = False) -> None:
    """LabelFormatError unless the build of ``root`` finished without failed sequences (all
    shards of a sharded build); ``allow_partial`` accepts an unfinished one on purpose."""
    root = Path(root)
    if allow_partial or not (root / "build_config.yaml").is_file():
        return
    advice = "finish it (run the same cam4docc build again), or pass --allow-partial to use it as it is"
    summaries = [root / SUMMARY] if (root / SUMMARY).is_file() else []
    if not summaries:  # a sharded build: every shard's summary
        names = os.listdir(root) if root.is_dir() else []
        shards = {(int(m[1]), int(m[2])) for m in map(_SHARD.fullmatch, names) if m}
        counts = {count for _, count in shards}
        if len(counts) != 1 or {index for index, _ in shards} != set(range(max(counts))):
            raise LabelFormatError(f"{root}: no {SUMMARY}, so its build did not finish; "
                                   f"{advice}")
        summaries = [root / f"build_summary_shard{index}of{count}.json" for index, count in sorted(shards)]
    failed = sum(_failed(path) for path in summaries)
    if failed:
        raise LabelFormatError(f"{root}: the build skipped {failed} sequences with bad input (listed in "
                               f"{summaries[0].name}); {advice}")
