"""``cam4docc convert-checkpoint --from powerbev IN.ckpt --out OUT.ckpt [--config powerbev]``: a
PowerBEV checkpoint (github EdwardLeeLPZ/PowerBEV: its PyTorch Lightning training module's
``state_dict``, the network under ``model.``) -> a cam4docc checkpoint of the ``powerbev`` preset
that ``cam4docc predict --ckpt`` uses as is.

Read with ``torch.load(weights_only=True)``: nothing in it can run code. Lightning 1.2 (PowerBEV's)
keys its callbacks' states by their classes (``callbacks: {ModelCheckpoint: {...}}``): that one
class name is admitted, as an empty stand-in class that is only a dictionary key; nothing else.
The tensors are renamed by ``powerbev_keys`` and must fit the preset's network exactly;
PowerBEV's grid and frustum constants must equal the preset's (another BEV range, resolution or
image size is refused, naming the tensor). The metrics' running sums that Lightning may store
beside the network are dropped; any other entry is an error.
"""

from __future__ import annotations

import argparse
import dataclasses
import io as _bytes
from typing import Any

#: Entries of PowerBEV's training module that are not the network (its metrics' states).
NON_NETWORK_PREFIXES = ("metric_iou_val.", "metric_panoptic_val.")
#: The class Lightning 1.2 pickles as a key of ``callbacks`` (PowerBEV's train.py uses it).
MODEL_CHECKPOINT_CLASS = ("pytorch_lightning.callbacks.model_checkpoint", "ModelCheckpoint")


def callback_key_class() -> type:
    """An empty class under Lightning's ``ModelCheckpoint`` name: what torch's weights-only loader
    returns for that name (used only as a dictionary key; never instantiated)."""
    module, name = MODEL_CHECKPOINT_CLASS
    return type(name, (), {"__module__": module, "__qualname__": name})


def load_powerbev_checkpoint(path: str) -> dict:
    """The checkpoint at ``path``, loaded weights-only (module docstring)."""
    import torch

    from cam4docc.models.weights_file import load_weights_file

    with torch.serialization.safe_globals([callback_key_class()]):
        checkpoint = load_weights_file(path, "convert-checkpoint IN")
    return checkpoint


def powerbev_network_state(checkpoint: Any, source: str) -> dict:
    """The network's tensors (``model.`` removed) of a Lightning checkpoint (or of a bare state dict
    of PowerBEV's model); ConfigError when there are none or an entry is neither network nor metric."""
    from cam4docc.config import ConfigError

    state = checkpoint.get("state_dict", checkpoint) if isinstance(checkpoint, dict) else None
    if not isinstance(state, dict) or not state:
        raise ConfigError(f"{source}: not a PowerBEV checkpoint (no 'state_dict' of tensors)")
    state = {key.removeprefix("module."): value for key, value in state.items()}
    if not any(key.startswith("model.") for key in state):
        return state  # a bare state dict of PowerBEV's model
    other = [k for k in state if not k.startswith(("model.", *NON_NETWORK_PREFIXES))]
    if other:
        raise ConfigError(f"{source}: entries that are neither PowerBEV's network nor its metrics: {other[:4]}")
    return {k.removeprefix("model."): v for k, v in state.items() if k.startswith("model.")}


def preset_grid(model) -> dict:
    """PowerBEV's constant tensors for our model's preset: bev_resolution, bev_start_position,
    bev_dimension (per x, y, z) and its frustum (``D x h x w x 3``)."""
    import torch

    bounds = model.bounds
    rows = [model.powerbev.x_bound, model.powerbev.y_bound, model.powerbev.z_bound]
    return {"bev_resolution": bounds[:, 2].clone(),
            "bev_start_position": torch.tensor([r[0] + r[2] / 2.0 for r in rows]),
            "bev_dimension": torch.tensor([round((r[1] - r[0]) / r[2]) for r in rows]),
            "frustum": model.frustum.clone()}


def convert(input_path: str, out: str, config_name: str = "powerbev") -> dict[str, Any]:
    """Convert ``input_path`` (a PowerBEV checkpoint) to ``out`` for the preset ``config_name``;
    returns a summary (tensors, values, the checkpoint's epoch and step when it has them)."""
    import torch

    from cam4docc.config import ConfigError, resolve_config_path, to_dict
    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.module import CHECKPOINT_KEY
    from cam4docc.io.atomic import atomic_write_bytes
    from cam4docc.models import build_model
    from cam4docc.models.baselines.powerbev_keys import from_powerbev_state

    checkpoint = load_powerbev_checkpoint(input_path)
    powerbev = powerbev_network_state(checkpoint, input_path)
    # PowerBEV's weights were trained on frame t = -1 too: its centres are found there, as its code does
    config = load_experiment(resolve_config_path(config_name), ["model.powerbev.centres_from_past=true"])
    if config.model.name != "powerbev":
        raise ConfigError(f"--config {config_name}: model.name is {config.model.name!r}, not powerbev")
    model = build_model(dataclasses.replace(config.model, pretrained=None, pretrained_path=None))
    state = from_powerbev_state(powerbev, model.state_dict(), config.model.powerbev.trunk, preset_grid(model),
                                f"{input_path} (for {config_name})")
    payload = {
        "state_dict": {f"model.{key}": value.detach().clone() for key, value in state.items()},
        CHECKPOINT_KEY: {"config": to_dict(config), "skipped_batches": 0,
                         "converted_from": {"source": "powerbev", "file": str(input_path)}},
    }
    buffer = _bytes.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(out, buffer.getvalue())
    return {"tensors": len(state), "values": sum(v.numel() for v in state.values() if v.is_floating_point()),
            "epoch": checkpoint.get("epoch") if isinstance(checkpoint, dict) else None,
            "global_step": checkpoint.get("global_step") if isinstance(checkpoint, dict) else None}


def run(args: argparse.Namespace) -> int:
    from cam4docc.errors import UserError
    from cam4docc.models.baselines.powerbev_keys import PowerBEVKeyError

    config = args.config or "powerbev"
    try:
        summary = convert(args.input, args.out, config)
    except PowerBEVKeyError as error:
        raise UserError(str(error)) from error
    print(f"{args.out}: {summary['tensors']} tensors of PowerBEV for the {config} preset "
          f"({summary['values'] / 1e6:.2f} M values; epoch {summary['epoch']}, step {summary['global_step']})")
    return 0
