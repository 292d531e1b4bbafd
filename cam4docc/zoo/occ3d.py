"""The zoo entry of the Occ3D occupancy-input forecaster (``models.occ3d_forecaster``).

One entry, ``occ3d-forecaster`` in ``cam4docc/zoo/weights/``: ``NAME.pt``, the state dict in
half precision (``zoo.half_state_dict``), and ``NAME.json``, its provenance as the Cam4DOcc
entries have it (command, commit, world, steps, minutes, machine) with ``protocol: occ3d`` and,
as ``config``, the model's constructor options (``Occ3DForecaster.options``) and its training's
(``train``). ``load_forecaster`` rebuilds the model from those options and loads the weights
strictly. Written by ``benchmarks/bench_occ3d.py --save-zoo``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from cam4docc import zoo
from cam4docc.io.atomic import atomic_path, atomic_write_json

#: The protocol named in the entry's record (``zoo.list_entries(protocol=...)``).
PROTOCOL = "occ3d"
#: The entry's name.
ENTRY = "occ3d-forecaster"
#: Its table row (with ``zoo_rows.ZOO_SUFFIX`` in the demo).
METHOD = "Occ3D forecaster"


def save_forecaster(model, provenance: dict[str, Any], name: str = ENTRY,
                    zoo_dir: str | os.PathLike | None = None) -> zoo.ZooEntry:
    """Write ``model`` (an ``Occ3DForecaster``) as entry ``name`` of ``zoo_dir`` (default: the
    shipped zoo), atomically. ``provenance``: command, world {seed, scenes, frames_per_scene},
    steps, minutes, train (its options) and anything more; the commit, machine, parameters and
    the model's options (``config``) are added here."""
    weights = (zoo.ZOO_DIR if zoo_dir is None else Path(zoo_dir)) / f"{name}.pt"
    with atomic_path(weights) as tmp:
        torch.save(zoo.half_state_dict(model), tmp)
    record = {"format": zoo.FORMAT, "version": zoo.FORMAT_VERSION, "protocol": PROTOCOL, "name": name,
              "method": METHOD, "method_key": name, **provenance, "commit": provenance.get("commit", zoo.git_commit()),
              "machine": zoo.machine(), "parameters": sum(p.numel() for p in model.parameters()),
              "config": dict(model.options)}
    atomic_write_json(weights.with_suffix(".json"), record)
    return zoo.ZooEntry(name, weights, record)


def load_forecaster(name: str = ENTRY, zoo_dir: str | os.PathLike | None = None):
    """(entry, ``Occ3DForecaster`` in eval mode, float32 on the CPU) of zoo entry ``name``; a
    ``zoo.ZooError`` names the file when it is missing or does not fit the current model."""
    from cam4docc.models.occ3d_forecaster import Occ3DForecaster
    from cam4docc.models.weights_file import load_weights_file

    entry = zoo.find(name, zoo_dir, protocol=PROTOCOL)
    try:
        model = Occ3DForecaster(**entry.provenance["config"])
    except TypeError as error:
        raise zoo.ZooError(f"zoo entry {entry.name}: its options no longer build the model: {error}") from error
    state = load_weights_file(entry.weights, f"zoo entry {entry.name}", zoo.ZooError)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as error:
        raise zoo.ZooError(f"zoo entry {entry.weights}: does not fit the current model: {error}") from error
    return entry, model.float().eval()
