"""Forecasts of the Occ3D protocol's camera track (``cam4docc predict --protocol occ3d``).

For each window, the camera-track OCFNet (``engine.train_occ3d_camera``) forecasts the present
and the ``Nf`` future key frames in the *present* ego frame at model resolution
(``(Nf + 1) x 18 x X' x Y' x Z'`` logits). Each future step k is turned into what the protocol
scores: the arg-max class at model resolution, decoded to the 200 x 200 x 16 grid
(``data.occ3d_camera.decode_classes``: repeated, then with the train windows' height profile only
the layers its class fills, so a ground voxel of 1.6 m is one layer of road, not four), mapped
back to the Occ3D labels (``data.occ3d_camera.to_occ3d_labels``: class 0 -> 17 free), and
moved into future key frame k's own ego frame with the root's ego poses
(``io.occ3d.move_to_frame``; where frame k leaves the present grid: free). The forecast of a
window, ``Nf x 200 x 200 x 16`` uint8, is written with ``io.occ3d.write_forecast`` for
``cam4docc eval --protocol occ3d --pred NAME=DIR``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import numpy as np
import torch

from cam4docc import occ3d
from cam4docc.arguments import add_data
from cam4docc.config import save_config
from cam4docc.data.dataset import collate
from cam4docc.data.occ3d_camera import Occ3DCameraDataset, decode_classes, to_occ3d_labels
from cam4docc.engine.train_occ3d_camera import (
    Occ3DCameraConfig,
    build_camera_model,
    camera_config_from_mapping,
    resolve_device,
)
from cam4docc.io.atomic import atomic_write_json
from cam4docc.io.occ3d import forecast_path, move_to_frame, write_forecast

EXAMPLE = ("cam4docc predict --protocol occ3d --ckpt runs/camera/checkpoints/last.pt --data built_occ3d "
           "--out pred_camera")


def load_camera_checkpoint(path: str | os.PathLike) -> tuple[Occ3DCameraConfig, torch.nn.Module, np.ndarray]:
    """(config, model in eval mode on the CPU, its height profile ``18 x 16``) of a camera-track
    checkpoint (``OUT/checkpoints/last.pt``); a ConfigError names the file when it is not one or
    does not fit the current model."""
    from cam4docc.config import ConfigError
    from cam4docc.models.weights_file import load_weights_file

    state = load_weights_file(path, "camera-track checkpoint")
    if not isinstance(state, dict) or not {"model", "config", "height_profile"} <= set(state):
        raise ConfigError(f"camera-track checkpoint {path}: not one (no 'model', 'config' and 'height_profile'; "
                          "was it written by cam4docc train --protocol occ3d?)")
    config = camera_config_from_mapping(state["config"], str(path))
    model, _ = build_camera_model(config)
    try:
        model.load_state_dict(state["model"], strict=True)
    except RuntimeError as error:
        raise ConfigError(f"camera-track checkpoint {path}: does not fit the current model: {error}") from error
    profile = np.asarray(state["height_profile"], np.float32)
    if profile.shape != (config.model.num_classes, occ3d.SHAPE[2]):
        raise ConfigError(f"camera-track checkpoint {path}: height_profile of shape {profile.shape}, expected "
                          f"{(config.model.num_classes, occ3d.SHAPE[2])}")
    return config, model.eval(), profile


def to_protocol_frames(classes: np.ndarray, root, sequence_id: str, factor: int,
                       profile: np.ndarray | None = None) -> np.ndarray:
    """Forecast model classes ``Nf x X' x Y' x Z'`` (present ego frame, t = 1..Nf) -> Occ3D labels
    ``Nf x 200 x 200 x 16`` uint8, step k in future key frame k's own ego frame (``profile``:
    ``decode_classes``'s height profile, None: plain repetition)."""
    tokens = root.frame_tokens(sequence_id)
    present = tokens[root.num_past - 1]
    steps = []
    for k, step in enumerate(classes):
        full = to_occ3d_labels(decode_classes(step, factor, profile))
        future = tokens[root.num_past + k]
        steps.append(move_to_frame(full, root.target_from_frame(future, present), fill=occ3d.FREE))
    return np.stack(steps)


@torch.no_grad()
def forecast_window(model: torch.nn.Module, dataset: Occ3DCameraDataset, index: int, profile: np.ndarray | None,
                    device: str = "cpu") -> np.ndarray:
    """The model's forecast of item ``index`` of ``dataset``: ``Nf x 200 x 200 x 16`` uint8 Occ3D
    labels, each step in its own future ego frame (module docstring)."""
    model.eval()
    batch = collate([dataset[index]])
    inputs = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
    classes = model(inputs)["occupancy_logits"][0, 1:].argmax(1).to(torch.uint8).cpu().numpy()
    return to_protocol_frames(classes, dataset.root, batch["sequence_id"][0], dataset.spec.voxel_factor, profile)


def write_camera_forecasts(model: torch.nn.Module, config: Occ3DCameraConfig, profile: np.ndarray | None, root,
                           out: str | os.PathLike, split: str | None = "val", device: str = "cpu",
                           dataroot: str | None = None, checkpoint: str | None = None) -> int:
    """Write the forecast of every window of ``split`` (None: all) of ``root`` into ``out``, with
    the resolved config (``OUT/config.yaml``) and a summary (``OUT/result.json``: ``checkpoint``,
    the root, split, windows, seconds); returns how many windows."""
    data = dataclasses.replace(config.data, augment=False, cache=False, depth_targets=False,
                               **({"dataroot": dataroot} if dataroot else {}))
    dataset = Occ3DCameraDataset(root, split, config.input_spec(), data, train=False)
    model = model.to(device)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, out / "config.yaml")
    started = time.time()
    for index, sid in enumerate(dataset.sequence_ids):
        write_forecast(forecast_path(out, sid), forecast_window(model, dataset, index, profile, device))
    elapsed = time.time() - started
    atomic_write_json(out / "result.json", {
        "checkpoint": None if checkpoint is None else str(checkpoint), "data": str(root.root), "split": split,
        "windows": len(dataset), "seconds": round(elapsed, 3),
        "seconds_per_window": round(elapsed / max(len(dataset), 1), 3)})
    return len(dataset)


# --------------------------------------------------------------------------- cam4docc predict --protocol occ3d
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--protocol", choices=("occ3d",), required=True,
                        help="occ3d: the Occ3D protocol's camera track (docs/occ3d.md, 'The camera track')")
    parser.add_argument("--ckpt", required=True, help="camera-track checkpoint (OUT/checkpoints/last.pt of "
                                                      "cam4docc train --protocol occ3d)")
    add_data(parser, "built Occ3D root (cam4docc build --protocol occ3d)")
    parser.add_argument("--out", required=True, help="folder for the forecasts (PRED/<window>.npz)")
    parser.add_argument("--split", default="val", help="split to forecast, or 'all' (default: val)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--dataroot", default=None, help="where the camera images are, if not the index's")


def run(args: argparse.Namespace) -> int:
    from cam4docc.data.config import DataError
    from cam4docc.errors import UserError
    from cam4docc.io.occ3d import Occ3DFormatError
    from cam4docc.io.occ3d_root import Occ3DRoot

    try:
        root = Occ3DRoot(args.data)
        config, model, profile = load_camera_checkpoint(args.ckpt)
        split = None if args.split == "all" else args.split
        count = write_camera_forecasts(model, config, profile, root, args.out, split, resolve_device(args.device),
                                       args.dataroot, checkpoint=args.ckpt)
    except (Occ3DFormatError, DataError) as error:
        raise UserError(str(error)) from error
    print(f"{count} forecasts in {args.out}; score them with cam4docc eval --protocol occ3d --data {args.data} "
          f"--split {args.split} --pred camera={args.out}")
    return 0
