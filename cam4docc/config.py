"""Typed configuration: dataclasses with defaults, YAML presets and dotted overrides.

Every sub-system declares its own dataclass (``GridConfig`` below, ``ModelConfig`` in
``cam4docc.models``, ...). This module only knows how to fill any dataclass tree from
YAML and ``key.sub=value`` strings, check it, and write the resolved result.

A YAML file may name a parent with ``base: other.yaml`` (relative to itself); the child's
keys override the parent's, recursively. An unknown key fails loudly with its dotted path.

Example::

    cfg = load_config(TrainConfig, "cam4docc/configs/ocfnet/tiny.yaml", ["model.voxel_channels=32"])
    save_config(cfg, run_dir / "config.yaml")
"""

from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from cam4docc.geometry import VoxelGrid

T = TypeVar("T")

#: Folder of the YAML presets shipped inside the package (``cam4docc/configs/``, package data).
PRESET_DIR = Path(__file__).resolve().parent / "configs"


class ConfigError(ValueError):
    """A configuration value or key is wrong; the message names the dotted key."""


# --------------------------------------------------------------------------- shared configs
@dataclasses.dataclass
class GridConfig:
    """The voxel grid, in the present LIDAR_TOP frame (metres); default: the Cam4DOcc grid
    (``geometry.VoxelGrid``'s defaults)."""

    lower: tuple[float, float, float] = VoxelGrid.lower
    upper: tuple[float, float, float] = VoxelGrid.upper
    voxel_size: float = VoxelGrid.voxel_size


@dataclasses.dataclass
class SequenceConfig:
    """A sequence of N = num_past + num_future + 1 consecutive key frames."""

    num_past: int = 2
    num_future: int = 4

    @property
    def length(self) -> int:
        return self.num_past + self.num_future + 1


# --------------------------------------------------------------------------- loading
#: Folders of the experiment presets, searched in this order for a bare name.
EXPERIMENT_PRESET_DIRS = ("ocfnet", "baselines", "occprophet")


def preset_names() -> list[str]:
    """The experiment presets ``--config`` accepts by name (``tiny``, ``paper``, ``spc``, ...)."""
    return sorted(p.stem for folder in EXPERIMENT_PRESET_DIRS for p in (PRESET_DIR / folder).glob("*.yaml"))


def resolve_config_path(name_or_path: str | os.PathLike) -> Path:
    """An experiment preset name (``tiny``, ``paper``, ``efficient``, ``powerbev_tiny``, ``bev_ocfnet``, ``spc``,
    ...; also ``ocfnet/tiny``, ``models/tiny``) or a YAML path -> a path."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    candidates = [PRESET_DIR / folder / f"{name_or_path}.yaml" for folder in EXPERIMENT_PRESET_DIRS]
    for candidate in candidates + [PRESET_DIR / f"{name_or_path}.yaml"]:
        if candidate.is_file():
            return candidate
    raise ConfigError(f"config {str(name_or_path)!r}: no such file, and no preset of that name "
                      f"(presets: {', '.join(preset_names())})")


def _one_line(error: Exception) -> str:
    """PyYAML's multi-line messages (with a caret drawing) as one line."""
    return " ".join(str(error).split())


def read_yaml(path: str | os.PathLike, _chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read a YAML mapping, following ``base:`` links; errors name the file."""
    path = Path(path)
    if path.resolve() in _chain:
        raise ConfigError(f"{path}: its base: chain comes back to itself ({' -> '.join(p.name for p in _chain)})")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise ConfigError(f"{path}: cannot read YAML: {_one_line(error)}") from error
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    base = data.pop("base", None)
    if base is None:
        return data
    return merge_dicts(read_yaml(path.parent / base, _chain + (path.resolve(),)), data)


def merge_dicts(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Recursive merge; values of ``override`` win."""
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge_dicts(merged[key], value)
        else:
            merged[key] = value
    return merged


def parse_overrides(overrides: list[str] | None) -> dict[str, Any]:
    """``["model.voxel_channels=32", "optim.lr=1e-3"]`` -> nested dict (values parsed as YAML)."""
    nested: dict[str, Any] = {}
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key.sub=value")
        key, text = item.split("=", 1)
        node = nested
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {part} was set to a value by an earlier override")
        try:
            node[parts[-1]] = yaml.safe_load(text) if text != "" else ""
        except yaml.YAMLError as error:
            raise ConfigError(f"override {item!r}: cannot parse the value: {_one_line(error)}") from error
    return nested


def load_config(cls: type[T], path: str | os.PathLike | None = None, overrides: list[str] | None = None) -> T:
    """Defaults of ``cls`` <- YAML file (or preset name) <- dotted overrides, type-checked."""
    data: dict[str, Any] = {}
    if path is not None:
        data = read_yaml(resolve_config_path(path))
    data = merge_dicts(data, parse_overrides(overrides))
    return from_dict(cls, data)


def load_section(
    cls: type[T], path: str | os.PathLike | None, section: str, overrides: list[str] | None = None
) -> T:
    """One top-level section of a YAML file (e.g. ``model``) as dataclass ``cls``.

    ``overrides`` use the section's prefix (``model.voxel_channels=32``); others are ignored."""
    data: dict[str, Any] = {}
    if path is not None:
        data = read_yaml(resolve_config_path(path)).get(section, {}) or {}
    data = merge_dicts(data, parse_overrides(overrides).get(section, {}))
    return from_dict(cls, data, section + ".")


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    """Build dataclass ``cls`` from a nested mapping; unknown keys and bad types fail loudly."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {data!r}")
    fields = {field.name: field for field in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        names = ", ".join(f"{prefix}{key}" for key in unknown)
        raise ConfigError(f"unknown config key(s): {names} (known: {', '.join(sorted(fields))})")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, f"{prefix}{name}")
    return cls(**kwargs)


def _check_finite(value: Any, key: str) -> Any:
    """``value``, unless it is a NaN or infinite float: no option of ours means anything at those
    (``optim.lr=.inf`` trained until a non-finite loss, ``trainer.max_minutes=.nan`` failed deep
    inside Lightning without the key)."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{key}: must be a finite number, got {value}")
    return value


def _coerce(hint: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    _check_finite(value, key)  # whatever the type says (Any, a union, a list item)
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, key + ".")
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        for option in options:
            try:
                return _coerce(option, value, key)
            except ConfigError as error:
                if len(options) == 1:  # `float | None`: that type's own message says more
                    raise error from None
        raise ConfigError(f"{key}: {value!r} fits none of {hint}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{key}: {value!r} is not one of {list(args)}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
            items = [_coerce(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value))]
        else:
            item_type = args[0] if args else Any
            items = [_coerce(item_type, v, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return dict(value)
    if hint is Any:
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, str):  # YAML 1.1 reads "3e-4" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                raise ConfigError(f"{key}: expected a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return _check_finite(float(value), key)  # "nan", "1e999" as strings; an int too big for a float
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    return value


# --------------------------------------------------------------------------- saving
def to_dict(config: Any) -> dict[str, Any]:
    """Dataclass tree -> plain YAML/JSON-able dict (tuples become lists)."""

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, Path):
            return str(value)
        return value

    return plain(config)


def save_config(config: Any, path: str | os.PathLike) -> Path:
    """Write the resolved config as YAML, atomically (temporary name, then rename)."""
    from cam4docc.io.atomic import atomic_write_text

    path = Path(path)
    atomic_write_text(path, yaml.safe_dump(to_dict(config), sort_keys=False))
    return path
