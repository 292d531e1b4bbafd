"""The model zoo: trained weights of the demo's learned methods on the synthetic world, shipped
in the package (``cam4docc/zoo/weights/``).

Each entry is two files named by the entry (``<method key>_task<N>``): ``NAME.pt``, the model's
state dict in half precision (integer buffers as they are), and ``NAME.json``, its provenance:
the command that trained it, the commit, the synthetic world (seed, scenes, key frames), the
optimiser steps, the minutes, the machine and the resolved ExperimentConfig. ``load`` builds
the current model from that config and loads the weights strictly, so a model change that
breaks a shipped entry fails loudly (and the test of every shipped entry fails CI).
``as_checkpoint`` writes an entry as a training checkpoint, so ``cam4docc predict --ckpt``
and ``engine.predict.predict`` forecast with it unchanged.

The entries are trained by ``benchmarks/bench_forecast.py --save-zoo`` (docs/training.md).
An entry of another protocol (the Occ3D occupancy-input forecaster, ``cam4docc.zoo.occ3d``) has
its ``protocol`` named in its record and its model's options as ``config``; ``list_entries`` and
``find`` give the entries of one protocol (default ``cam4docc``: the ExperimentConfig ones).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

import torch
from torch import nn

from cam4docc.config import ConfigError, to_dict
from cam4docc.io.atomic import atomic_path, atomic_write_json

#: Where the shipped entries live (package data).
ZOO_DIR = Path(__file__).resolve().parent / "weights"
#: The shipped zoo's size limit (bytes, all files together).
MAX_ZOO_BYTES = 40 * 1024 * 1024
#: Format of the provenance JSON.
FORMAT = "cam4docc-zoo"
FORMAT_VERSION = 1


class ZooError(ConfigError):
    """A zoo entry is missing, malformed or does not fit the current model; names the file."""


@dataclasses.dataclass(frozen=True)
class ZooEntry:
    """One zoo entry: ``name`` (``<method key>_task<N>``), its files and provenance."""

    name: str
    weights: Path
    provenance: dict[str, Any]

    @property
    def method(self) -> str:
        """The table row of the method, e.g. "OCFNet-dagger"."""
        return str(self.provenance["method"])

    @property
    def task(self) -> int:
        """The task the model was trained on."""
        return int(self.provenance["config"]["task"])


def _folder(zoo_dir: str | os.PathLike | None) -> Path:
    """``zoo_dir``, or the shipped zoo (``ZOO_DIR``, read at call time) when None."""
    return ZOO_DIR if zoo_dir is None else Path(zoo_dir)


def entry_name(method_key: str, task: int) -> str:
    return f"{method_key}_task{int(task)}"


def machine() -> dict[str, Any]:
    """What trained it: platform, processor, logical cores, torch and its threads, the GPU if used."""
    info = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "torch": torch.__version__, "torch_threads": torch.get_num_threads()}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def git_commit(where: str | os.PathLike | None = None) -> str | None:
    """The commit of the source tree at ``where`` (default: this package's; ``+dirty`` when it has
    uncommitted changes); None outside git."""
    where = Path(__file__).resolve().parent if where is None else where
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, check=True)
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=where,
                                capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return commit.stdout.strip() + ("+dirty" if status.stdout.strip() else "")


def half_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """``model``'s state dict on the CPU with floating-point tensors in float16 (half the bytes)."""
    return {key: (value.detach().cpu().half() if value.is_floating_point() else value.detach().cpu().clone())
            for key, value in model.state_dict().items()}


def save(model: nn.Module, config, method_key: str, method: str, provenance: dict[str, Any],
         zoo_dir: str | os.PathLike | None = None) -> ZooEntry:
    """Write ``model`` (trained with the ExperimentConfig ``config``) as the entry
    ``<method_key>_task<config.task>`` of ``zoo_dir``: ``NAME.pt`` and ``NAME.json`` (atomically).
    ``provenance``: command, world {seed, scenes, frames_per_scene}, steps, minutes (anything
    more is kept); the commit, machine, parameters and resolved config are added here."""
    name = entry_name(method_key, config.task)
    zoo_dir = _folder(zoo_dir)
    weights = zoo_dir / f"{name}.pt"
    with atomic_path(weights) as tmp:
        torch.save(half_state_dict(model), tmp)
    record = {"format": FORMAT, "version": FORMAT_VERSION, "name": name, "method": method, "method_key": method_key,
              **provenance, "commit": provenance.get("commit", git_commit()), "machine": machine(),
              "parameters": sum(p.numel() for p in model.parameters()), "config": to_dict(config)}
    atomic_write_json(zoo_dir / f"{name}.json", record)
    return ZooEntry(name, weights, record)


#: The protocol of a record that names none: Cam4DOcc's tasks, an ExperimentConfig as its config.
CAM4DOCC_PROTOCOL = "cam4docc"


def list_entries(zoo_dir: str | os.PathLike | None = None, protocol: str = CAM4DOCC_PROTOCOL) -> list[ZooEntry]:
    """The entries of ``protocol`` in ``zoo_dir`` (sorted by name); a provenance file without
    weights, or one that is not a zoo record, is an error naming it."""
    import json

    entries = []
    for record_path in sorted(_folder(zoo_dir).glob("*.json")):
        try:
            record = json.loads(record_path.read_text())
        except (OSError, ValueError) as error:
            raise ZooError(f"zoo entry {record_path}: cannot read it: {error}") from error
        if not isinstance(record, dict) or record.get("format") != FORMAT or "config" not in record:
            raise ZooError(f"zoo entry {record_path}: not a {FORMAT} provenance record")
        if record.get("protocol", CAM4DOCC_PROTOCOL) != protocol:
            continue
        weights = record_path.with_suffix(".pt")
        if not weights.is_file():
            raise ZooError(f"zoo entry {record_path}: its weights {weights.name} are missing")
        entries.append(ZooEntry(record_path.stem, weights, record))
    return entries


def find(name: str, zoo_dir: str | os.PathLike | None = None, protocol: str = CAM4DOCC_PROTOCOL) -> ZooEntry:
    """The entry of ``protocol`` called ``name``; a ZooError listing the entries there are otherwise."""
    entries = {entry.name: entry for entry in list_entries(zoo_dir, protocol)}
    if name not in entries:
        raise ZooError(f"no zoo entry {name!r} in {_folder(zoo_dir)} (entries: {', '.join(entries) or 'none'})")
    return entries[name]


def load(entry: ZooEntry | str, zoo_dir: str | os.PathLike | None = None):
    """(ExperimentConfig, model in eval mode, float32 on the CPU) of a zoo entry, the weights
    loaded strictly into the model the current code builds from the entry's config."""
    from cam4docc.engine.config import from_mapping
    from cam4docc.models import build_model
    from cam4docc.models.weights_file import load_weights_file

    entry = find(entry, zoo_dir) if isinstance(entry, str) else entry
    try:
        config = from_mapping(entry.provenance["config"])
        # the entry holds every weight: no ImageNet start to fetch (model.pretrained)
        model = build_model(dataclasses.replace(config.model, pretrained=None, pretrained_path=None))
    except (ConfigError, TypeError, KeyError) as error:
        raise ZooError(f"zoo entry {entry.name}: its config no longer builds a model: {error}") from error
    state = load_weights_file(entry.weights, f"zoo entry {entry.name}", ZooError)
    try:  # load_state_dict casts the half-precision weights to the model's dtype
        model.load_state_dict(state, strict=True)
    except RuntimeError as error:
        raise ZooError(f"zoo entry {entry.weights}: does not fit the current model: {error}") from error
    return config, model.eval()


def as_checkpoint(entry: ZooEntry | str, path: str | os.PathLike, zoo_dir: str | os.PathLike | None = None) -> Path:
    """Write a zoo entry as a training checkpoint (what ``engine.module.load_checkpoint`` reads)
    at ``path``, after loading it strictly; returns ``path``."""
    from cam4docc.engine.module import CHECKPOINT_KEY

    config, model = load(entry, zoo_dir)
    checkpoint = {"state_dict": {f"model.{k}": v for k, v in model.state_dict().items()},
                  CHECKPOINT_KEY: {"config": to_dict(config), "skipped_batches": 0}}
    with atomic_path(path) as tmp:
        torch.save(checkpoint, tmp)
    return Path(path)


def set_decision(name: str, logit_adjustment: float, decision: dict[str, Any], val_scores: dict[str, Any],
                 zoo_dir: str | os.PathLike | None = None) -> ZooEntry:
    """Give the entry ``name`` the decision rule ``model.logit_adjustment`` (``cam4docc.models.decision``)
    without touching its weights: its config's value, ``decision`` (how it was chosen) and
    ``val_scores`` (at that rule) are written into its record, which must still build the model."""
    from cam4docc.engine.config import from_mapping

    entry = find(name, zoo_dir)
    record = dict(entry.provenance)
    record["config"] = {**record["config"], "model": {**record["config"]["model"],
                                                       "logit_adjustment": float(logit_adjustment)}}
    try:
        from_mapping(record["config"])
    except (ConfigError, TypeError, KeyError) as error:
        raise ZooError(f"zoo entry {name}: logit_adjustment {logit_adjustment}: {error}") from error
    record["decision"] = {"logit_adjustment": float(logit_adjustment), **decision}
    record["val_scores"] = {**record.get("val_scores", {}), **val_scores}
    atomic_write_json(_folder(zoo_dir) / f"{name}.json", record)
    return ZooEntry(name, entry.weights, record)


def zoo_bytes(zoo_dir: str | os.PathLike | None = None) -> int:
    """Bytes of every file in ``zoo_dir``."""
    return sum(p.stat().st_size for p in _folder(zoo_dir).glob("*") if p.is_file())
