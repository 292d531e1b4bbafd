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


def check_unique_tokens(tables: dict[str, list[dict]], table_root: str | os.PathLike,
                        token_index: dict[str, dict] | None = None) -> None:
    """SourceError naming the table and both records when two records of one table share a token.

    ``tables``: table name -> its records as the devkit loaded them (``<table_root>/<name>.json``).
    A devkit's token index keeps the last of two records silently, so the first would be lost.
    ``token_index``: that index, table -> {token: position} (both devkits build it as
    ``_token2ind``): fewer keys than records means a repeat, at no cost of our own; without it a
    set of the tokens tells (0.4 s of CPU per million records, docs/failure-modes.md D2). Only a
    table that repeats a token is walked again to find the pair."""
    for name, records in tables.items():
        index = (token_index or {}).get(name)
        distinct = len(index) if index is not None else len({record["token"] for record in records})
        if distinct == len(records):
            continue
        first: dict[str, int] = {}
        for position, record in enumerate(records):
            token = record["token"]
            if token in first:
                raise SourceError(
                    f"{Path(table_root) / (name + '.json')}: token {token!r} is held by two records, at positions "
                    f"{first[token]} and {position} of the table; a token must name one record"
                )
            first[token] = position


def walk_samples(scene: dict, get_sample, what: str) -> list[dict]:
    """The sample records of ``scene``, from its ``first_sample_token`` along each sample's ``next``.

    ``get_sample(token)``: the sample record (a devkit's ``get``); ``what`` names the scene in
    errors. SourceError when the chain comes back to a sample already walked (it would never end)."""
    samples, seen, token = [], set(), scene["first_sample_token"]
    while token:
        if token in seen:
            raise SourceError(f"{what}: its chain of samples comes back to sample {token} (a loop of 'next' tokens)")
        seen.add(token)
        samples.append(get_sample(token))
        token = samples[-1]["next"]
    return samples


def no_options(name: str, options: dict | None) -> None:
    """For a source without named options: a SourceError when some were given."""
    if options:
        raise SourceError(f"source {name!r} takes no options (got {', '.join(sorted(options))})")
