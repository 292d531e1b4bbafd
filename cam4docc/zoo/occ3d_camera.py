"""The zoo entries of the Occ3D protocol's camera track (``engine.train_occ3d_camera``).

One entry per network (``ENTRIES``: ``occ3d-camera-ocfnet``, ``occ3d-camera-occprophet``) in
``cam4docc/zoo/weights/``: ``NAME.pt``, the state dict in half precision
(``zoo.half_state_dict``), and ``NAME.json``, its provenance as the other entries have it
(command, commit, world, steps, minutes, machine) with ``protocol: occ3d``, ``track: camera``, the run's
resolved config (``config``: ``Occ3DCameraConfig``) and its ``height_profile`` (how its forecasts
are decoded to 0.4 m; ``data.occ3d_camera.decode_classes``). ``load_camera_entry`` rebuilds the
model from that config and loads the weights strictly. Written from a training checkpoint by
``save_camera_entry`` (``benchmarks/bench_occ3d_camera.py --save-zoo``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cam4docc import zoo
from cam4docc.io.atomic import atomic_path, atomic_write_json
from cam4docc.zoo.occ3d import PROTOCOL

#: ``model.name`` -> (the entry's name, its table row (with ``zoo_rows.ZOO_SUFFIX`` in the demo)).
ENTRIES = {"ocfnet": ("occ3d-camera-ocfnet", "camera OCFNet"),
           "occprophet": ("occ3d-camera-occprophet", "camera OccProphet")}
ENTRY, METHOD = ENTRIES["ocfnet"]
#: The ``track`` of their records (the occupancy-input forecaster's entry has none).
TRACK = "camera"


def camera_entries(zoo_dir: str | os.PathLike | None = None) -> list[zoo.ZooEntry]:
    """The camera-track entries of ``zoo_dir`` (default: the shipped zoo), sorted by name."""
    return [entry for entry in zoo.list_entries(zoo_dir, protocol=PROTOCOL) if entry.provenance.get("track") == TRACK]


def save_camera_entry(checkpoint: str | os.PathLike, provenance: dict[str, Any], name: str | None = None,
                      zoo_dir: str | os.PathLike | None = None) -> zoo.ZooEntry:
    """Write the model of a camera-track ``checkpoint`` (``OUT/checkpoints/last.pt``) as entry
    ``name`` (default: its network's, ``ENTRIES``) of ``zoo_dir`` (default: the shipped zoo),
    atomically. ``provenance``: command, world {seed, scenes, frames_per_scene, windows}, steps,
    minutes and anything more; the commit, machine, parameters, config and height profile are
    added here."""
    from cam4docc.config import to_dict
    from cam4docc.engine.predict_occ3d_camera import load_camera_checkpoint

    config, model, profile = load_camera_checkpoint(checkpoint)
    default_name, method = ENTRIES.get(config.model.name, (f"occ3d-camera-{config.model.name}",
                                                           f"camera {config.model.name}"))
    name = name or default_name
    weights = (zoo.ZOO_DIR if zoo_dir is None else Path(zoo_dir)) / f"{name}.pt"
    with atomic_path(weights) as tmp:
        torch.save(zoo.half_state_dict(model), tmp)
    record = {"format": zoo.FORMAT, "version": zoo.FORMAT_VERSION, "protocol": PROTOCOL, "track": TRACK,
              "name": name, "method": method, "method_key": name, **provenance,
              "commit": provenance.get("commit", zoo.git_commit()),
              "machine": zoo.machine(), "parameters": sum(p.numel() for p in model.parameters()),
              "config": to_dict(config), "height_profile": np.round(profile, 4).tolist()}
    atomic_write_json(weights.with_suffix(".json"), record)
    return zoo.ZooEntry(name, weights, record)


def load_camera_entry(name: str = ENTRY, zoo_dir: str | os.PathLike | None = None):
    """(entry, ``Occ3DCameraConfig``, model in eval mode (float32, CPU), height profile ``18 x 16``)
    of zoo entry ``name``; a ``zoo.ZooError`` names the file when it is missing or does not fit
    the current model."""
    from cam4docc import occ3d
    from cam4docc.config import ConfigError
    from cam4docc.engine.train_occ3d_camera import build_camera_model, camera_config_from_mapping
    from cam4docc.models.weights_file import load_weights_file

    entry = zoo.find(name, zoo_dir, protocol=PROTOCOL)
    try:
        config = camera_config_from_mapping(entry.provenance["config"], f"zoo entry {entry.name}")
        model, _ = build_camera_model(config)
        profile = np.asarray(entry.provenance["height_profile"], np.float32)
    except (ConfigError, TypeError, KeyError) as error:
        raise zoo.ZooError(f"zoo entry {entry.name}: its record no longer builds the model: {error}") from error
    if profile.shape != (config.model.num_classes, occ3d.SHAPE[2]):
        raise zoo.ZooError(f"zoo entry {entry.name}: height_profile of shape {profile.shape}")
    state = load_weights_file(entry.weights, f"zoo entry {entry.name}", zoo.ZooError)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as error:
        raise zoo.ZooError(f"zoo entry {entry.weights}: does not fit the current model: {error}") from error
    return entry, config, model.float().eval(), profile
