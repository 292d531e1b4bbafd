"""The registry of dataset sources by name (``cam4docc build --source NAME``).

A source is a class ``Source(dataroot, version, occ_root=None)`` with

- ``name`` (str), ``version`` (str), ``dataroot`` (Path), ``frame_interval`` (seconds between
  key frames), ``has_occupancy`` (bool: nuScenes-Occupancy files were given);
- ``splits``: dict split name -> sorted scene names;
- ``scenes()`` -> list of ``cam4docc.sources.nuscenes.SceneInfo`` (token, name, split, num_frames);
- ``scene(token)`` -> ``cam4docc.sources.records.SceneRecord``.

Bad input raises ``cam4docc.sources.nuscenes.SourceError`` naming the file or record.
"""

from __future__ import annotations

import importlib
from pathlib import Path

#: name -> "module:callable(dataroot, version, occ_root=None)" returning a source.
SOURCES = {
    "nuscenes": "cam4docc.sources.nuscenes:NuScenesSource",
    "lyft": "cam4docc.builder.sources:open_lyft_source",
}


class UnknownSourceError(ValueError):
    """No source of that name, or its module is not installed."""


def source_options(name: str, config_path=None, overrides=None) -> dict:
    """The source's own named options: the ``<name>:`` section of the ``--config`` YAML, updated
    by ``<name>.KEY=VALUE`` overrides (e.g. ``lyft.visibility=lidar_points``)."""
    from cam4docc.config import merge_dicts, parse_overrides, read_yaml, resolve_config_path

    data = read_yaml(resolve_config_path(config_path)).get(name, {}) if config_path is not None else {}
    return merge_dicts(data or {}, parse_overrides(overrides).get(name, {}))


def open_source(name: str, dataroot, version: str, occ_root=None, options: dict | None = None):
    """Open source ``name`` on ``dataroot``/``version`` (nuScenes-Occupancy under ``occ_root``);
    ``options``: the source's named options (only sources that take them, e.g. lyft)."""
    if name not in SOURCES:
        raise UnknownSourceError(f"unknown source {name!r} (known: {', '.join(sorted(SOURCES))})")
    module_name, class_name = SOURCES[name].split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name != module_name:
            raise
        raise UnknownSourceError(f"source {name!r}: module {module_name} is not available in this install") from error
    if options and name != "lyft":
        raise UnknownSourceError(f"source {name!r} takes no options (got {', '.join(sorted(options))})")
    extra = {"options": options} if options else {}
    return getattr(module, class_name)(dataroot, version, occ_root=occ_root, **extra)


class LyftBuildSource:
    """``cam4docc.sources.lyft.LyftSource`` seen through the contract above (it lists scenes as
    records; the builder wants a cheap list first and one scene per worker)."""

    name = "lyft"
    has_occupancy = False

    def __init__(self, lyft_source):
        self.lyft_source = lyft_source
        self.version = lyft_source.version
        self.dataroot = Path(lyft_source.dataroot)
        self.frame_interval = float(lyft_source.frame_interval)
        self.options = lyft_source.resolved_options()  # recorded in index.json
        splits: dict[str, list[str]] = {}
        for scene_name in lyft_source.scene_names():
            split = self._split_of(scene_name)
            splits.setdefault(split, []).append(scene_name)
        self.splits = {split: sorted(names) for split, names in splits.items()}

    def _split_of(self, scene_name: str) -> str | None:
        return self.lyft_source._splits.get(scene_name) or None

    def scenes(self):
        from cam4docc.sources.nuscenes import SceneInfo

        return [
            SceneInfo(s["token"], s["name"], self._split_of(s["name"]), int(s["nbr_samples"]))
            for s in self.lyft_source.lyft.scene
        ]

    def scene(self, token: str):
        from cam4docc.sources.nuscenes import SourceError

        try:
            return self.lyft_source.read_scene(self.lyft_source.lyft.get("scene", token))
        except ValueError as error:  # LyftSourceError and geometry errors, named by the adapter
            raise SourceError(str(error)) from error


def open_lyft_source(dataroot, version: str, occ_root=None, options: dict | None = None) -> LyftBuildSource:
    """The Lyft source for the builder; Lyft has boxes only (task 1), so no ``occ_root``.
    ``options``: ``cam4docc.sources.lyft.LyftOptions`` fields (visibility rule, split file, ...)."""
    from cam4docc.sources.nuscenes import SourceError

    if occ_root is not None:
        raise UnknownSourceError("source 'lyft': has no occupancy labels; drop --occ-root (task 1 only)")
    try:
        from cam4docc.sources.lyft import LyftSource
    except ModuleNotFoundError:
        raise UnknownSourceError("source 'lyft': cam4docc.sources.lyft is not available in this install") from None
    try:
        from cam4docc.config import from_dict
        from cam4docc.sources.lyft import LyftOptions

        return LyftBuildSource(LyftSource(dataroot, version, from_dict(LyftOptions, options or {}, "lyft.")))
    except ValueError as error:
        raise SourceError(str(error)) from error
