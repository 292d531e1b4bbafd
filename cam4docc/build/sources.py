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

#: name -> "module:class". The Lyft adapter is written against the same contract.
SOURCES = {
    "nuscenes": "cam4docc.sources.nuscenes:NuScenesSource",
    "lyft": "cam4docc.sources.lyft:LyftSource",
}


class UnknownSourceError(ValueError):
    """No source of that name, or its module is not installed."""


def open_source(name: str, dataroot, version: str, occ_root=None):
    """Open source ``name`` on ``dataroot``/``version`` (nuScenes-Occupancy under ``occ_root``)."""
    if name not in SOURCES:
        raise UnknownSourceError(f"unknown source {name!r} (known: {', '.join(sorted(SOURCES))})")
    module_name, class_name = SOURCES[name].split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name != module_name:
            raise
        raise UnknownSourceError(f"source {name!r}: module {module_name} is not available in this install") from None
    return getattr(module, class_name)(dataroot, version, occ_root=occ_root)
