"""What every dataset source implements (``Source``), its errors, and the registry by name
(``cam4docc build --source NAME``). The builder sees sources through this module only."""

from __future__ import annotations

import dataclasses
import importlib
import os
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from cam4docc.sources.records import SceneRecord


class SourceError(ValueError):
    """A dataset folder, table, file, record or option is missing or malformed; the message names it."""


class UnknownSourceError(SourceError):
    """No source of that name, or its module is not installed."""


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    """A scene as listed before it is read: ``num_frames`` key frames; ``split`` None: in no split."""

    token: str
    name: str
    split: str | None
    num_frames: int


@runtime_checkable
class Source(Protocol):
    """A dataset read through its own devkit. ``frame_interval``: seconds between key frames;
    ``has_occupancy``: nuScenes-Occupancy files were given; ``splits``: split -> sorted scene names."""

    name: str
    version: str
    dataroot: Path
    frame_interval: float
    has_occupancy: bool
    splits: dict[str, list[str]]

    def scenes(self) -> list[SceneInfo]:
        """Every scene, cheaply (no scene is read)."""

    def scene(self, token: str) -> SceneRecord:
        """One scene with all its key frames; SourceError naming the record when it is broken."""

    def resolved_options(self) -> dict[str, Any]:
        """The source's named options in effect (JSON-able, recorded in index.json); {} if none."""


#: name -> "module:opener"; an opener is ``(dataroot, version, occ_root=None, options=None) -> Source``.
SOURCES = {
    "nuscenes": "cam4docc.sources.nuscenes:open_nuscenes",
    "lyft": "cam4docc.sources.lyft:open_lyft_source",
}


def source_options(name: str, config_path: str | os.PathLike | None = None, overrides: list[str] | None = None) -> dict:
    """The source's own named options: the ``<name>:`` section of the ``--config`` YAML, updated
    by ``<name>.KEY=VALUE`` overrides (e.g. ``lyft.visibility=lidar_points``)."""
    from cam4docc.config import merge_dicts, parse_overrides, read_yaml, resolve_config_path

    data = read_yaml(resolve_config_path(config_path)).get(name, {}) if config_path is not None else {}
    return merge_dicts(data or {}, parse_overrides(overrides).get(name, {}))


def open_source(name: str, dataroot: str | os.PathLike, version: str, occ_root: str | os.PathLike | None = None,
                options: dict | None = None) -> Source:
    """Open source ``name`` on ``dataroot``/``version`` (nuScenes-Occupancy under ``occ_root``)
    with its named ``options``; a source that takes none refuses them."""
    if name not in SOURCES:
        raise UnknownSourceError(f"unknown source {name!r} (known: {', '.join(sorted(SOURCES))})")
    module_name, opener = SOURCES[name].split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        raise UnknownSourceError(f"source {name!r}: {error} (is its devkit installed?)") from error
    return getattr(module, opener)(dataroot, version, occ_root=occ_root, options=options or None)


def no_options(name: str, options: dict | None) -> None:
    """For a source without named options: a SourceError when some were given."""
    if options:
        raise SourceError(f"source {name!r} takes no options (got {', '.join(sorted(options))})")
