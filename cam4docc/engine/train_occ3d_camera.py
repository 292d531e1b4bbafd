"""The Occ3D protocol's camera track: OCFNet trained to forecast the 18 labels from the cameras
(``cam4docc train --protocol occ3d``; docs/occ3d.md, "The camera track").

The config (``Occ3DCameraConfig``, preset ``cam4docc/configs/occ3d/ocfnet_camera.yaml``) has the
sections ``model`` (a ``ModelConfig``: the Occ3D grid, 18 classes, 4 + 1 input and 6 future
frames), ``data`` (``DataConfig``), ``optim`` (``OptimConfig``) and ``train``
(``Occ3DCameraTrainConfig``). Batches come from ``data.occ3d_camera.Occ3DCameraDataset``; the loss
is OCFNet's (``build_loss``: occupancy cross-entropy, depth, image-space classes; no flow).

Why a loop of its own and not the Lightning engine (``engine.train``): the engine's
``ExperimentConfig`` derives ``model.num_classes`` from a Cam4DOcc task (2, 3, 9 or 10 classes), its
DataModule reads Cam4DOcc roots, and its validation scores Cam4DOcc's GMO / GSO IoU; the Occ3D
metric scores each future step in its own ego frame at 0.4 m (``engine.predict_occ3d_camera``
writes those forecasts for ``cam4docc eval --protocol occ3d``). The loop keeps the engine's
optimisation: AdamW, the image trunk at ``backbone_lr_multiplier`` x lr, linear warm-up then
cosine decay (here over the run's progress, the larger of steps / ``max_steps`` and time /
``max_minutes``), gradient clipping, and precise BatchNorm statistics at the end. It writes
``OUT/config.yaml``, ``OUT/checkpoints/last.pt`` (every ``checkpoint_every_n_steps`` and at the
end; ``resume=True`` continues from it, with the checkpoint's model, data and optimiser settings and
the ``train`` limits given now) and ``OUT/result.json``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cam4docc import occ3d
from cam4docc.config import (
    ConfigError,
    from_dict,
    merge_dicts,
    parse_overrides,
    read_yaml,
    resolve_config_path,
    save_config,
    to_dict,
)
from cam4docc.data.config import DataConfig
from cam4docc.data.dataset import InputSpec, collate
from cam4docc.data.occ3d_camera import NUM_MODEL_CLASSES, UNKNOWN, Occ3DCameraDataset, height_profile
from cam4docc.engine.config import OptimConfig
from cam4docc.models.config import ModelConfig

#: The camera track's preset (``resolve_config_path`` name).
PRESET = "occ3d/ocfnet_camera"
CHECKPOINT = Path("checkpoints") / "last.pt"


@dataclasses.dataclass
class Occ3DCameraTrainConfig:
    """``max_minutes`` of wall time and / or ``max_steps`` (None: no limit; one must be set);
    ``class_balance``: replace ``model.loss.class_weights`` by ``1 / ln(class_balance + share)``
    of each class's share of the train targets (None: keep them); checkpoints every
    ``checkpoint_every_n_steps`` (0: only at the end); ``precise_bn_batches`` training batches
    recompute the BatchNorm statistics at the end; ``device``: ``auto``, ``cpu`` or ``cuda``."""

    max_minutes: float | None = 5.0
    max_steps: int | None = None
    class_balance: float | None = 1.2
    checkpoint_every_n_steps: int = 100
    log_every_n_steps: int = 10
    precise_bn_batches: int = 4
    seed: int = 0
    split: str = "train"
    device: str = "auto"

    def __post_init__(self) -> None:
        if self.max_minutes is None and self.max_steps is None:
            raise ConfigError("train.max_minutes or train.max_steps must be set")
        if (self.max_minutes is not None and self.max_minutes <= 0) or (self.max_steps is not None
                                                                        and self.max_steps < 1):
            raise ConfigError("train.max_minutes must be > 0 and train.max_steps >= 1")
        if self.class_balance is not None and self.class_balance <= 1.0:
            raise ConfigError(f"train.class_balance: must be > 1 (a weight 1 / ln(offset + share)), "
                              f"got {self.class_balance}")


@dataclasses.dataclass
class Occ3DCameraConfig:
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    train: Occ3DCameraTrainConfig = dataclasses.field(default_factory=Occ3DCameraTrainConfig)

    def input_spec(self) -> InputSpec:
        m = self.model
        return InputSpec(tuple(m.image_size), tuple(m.cameras), m.num_past, m.num_future, m.voxel_factor)


def check_camera_config(config: Occ3DCameraConfig, origin: str) -> Occ3DCameraConfig:
    """ConfigError naming ``origin`` when the model does not forecast the Occ3D grid's 18 classes."""
    m = config.model
    if m.num_classes != NUM_MODEL_CLASSES:
        raise ConfigError(f"{origin}: model.num_classes must be {NUM_MODEL_CLASSES} (free + the 17 Occ3D labels), "
                          f"got {m.num_classes}")
    grid = (tuple(m.grid.lower), tuple(m.grid.upper), float(m.grid.voxel_size))
    if grid != (occ3d.GRID.lower, occ3d.GRID.upper, occ3d.GRID.voxel_size):
        raise ConfigError(f"{origin}: model.grid must be the Occ3D grid {occ3d.GRID.lower} .. {occ3d.GRID.upper} at "
                          f"{occ3d.GRID.voxel_size} m, got {grid}")
    return config


def load_camera_config(path: str | os.PathLike | None = PRESET, overrides: list[str] | None = None,
                       ) -> Occ3DCameraConfig:
    """The preset or YAML ``path`` with ``section.key=value`` overrides, checked."""
    resolved = resolve_config_path(path or PRESET)
    data = merge_dicts(read_yaml(resolved), parse_overrides(overrides))
    return check_camera_config(from_dict(Occ3DCameraConfig, data), str(resolved))


def camera_config_from_mapping(data: dict, origin: str) -> Occ3DCameraConfig:
    """A config stored in a checkpoint or a zoo record."""
    return check_camera_config(from_dict(Occ3DCameraConfig, data), origin)


def model_label_weights(dataset: Occ3DCameraDataset, offset: float) -> list[float]:
    """18 cross-entropy weights ``1 / ln(offset + f_c)`` of each model class's share f_c of the
    dataset's targets (all frames t = 0..Nf, model resolution, unknown voxels left out)."""
    counts = np.zeros(NUM_MODEL_CLASSES, np.int64)
    for sid in dict.fromkeys(dataset.sequence_ids):
        labels = dataset.targets(sid)
        counts += np.bincount(labels[labels != UNKNOWN].ravel(), minlength=NUM_MODEL_CLASSES)
    return [round(float(w), 4) for w in 1.0 / np.log(offset + counts / max(counts.sum(), 1))]


def resolve_device(name: str) -> str:
    return ("cuda" if torch.cuda.is_available() else "cpu") if name == "auto" else name


def _to(batch: dict, device: str) -> dict:
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


def _learning_rate_factor(step: int, progress: float, optim: OptimConfig) -> float:
    """Linear warm-up over ``optim.warmup_steps``, then cosine to ``min_lr_ratio`` over ``progress`` (0..1)."""
    if step < optim.warmup_steps:
        return optim.warmup_start_ratio + (1.0 - optim.warmup_start_ratio) * step / optim.warmup_steps
    return optim.min_lr_ratio + (1.0 - optim.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def build_camera_model(config: Occ3DCameraConfig) -> tuple[torch.nn.Module, torch.nn.Module]:
    from cam4docc.models import build_loss, build_model

    return build_model(config.model), build_loss(config.model)


def make_optimiser(model: torch.nn.Module, optim: OptimConfig) -> torch.optim.AdamW:
    """AdamW of ``optim``, the image trunk (``backbone_prefix``) at ``backbone_lr_multiplier`` x lr."""
    backbone = [p for n, p in model.named_parameters() if n.startswith(optim.backbone_prefix)]
    rest = [p for n, p in model.named_parameters() if not n.startswith(optim.backbone_prefix)]
    groups = [{"params": rest, "lr": optim.lr}] + (
        [{"params": backbone, "lr": optim.lr * optim.backbone_lr_multiplier}] if backbone else [])
    return torch.optim.AdamW(groups, lr=optim.lr, weight_decay=optim.weight_decay, betas=optim.betas)


def train_step(model, loss, optimiser, batch: dict, grad_clip: float | None, step: int) -> dict[str, float]:
    """One optimiser step on ``batch``; returns the loss terms. A non-finite loss stops with the step and windows."""
    terms = loss(model(batch), batch)
    if not torch.isfinite(terms["total"]):
        raise FloatingPointError(f"non-finite loss at step {step} on windows {batch['sequence_id']}: "
                                 + ", ".join(f"{k}={float(v):.4g}" for k, v in terms.items()))
    optimiser.zero_grad(set_to_none=True)
    terms["total"].backward()
    if grad_clip:
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimiser.step()
    return {k: round(float(v.detach()), 5) for k, v in terms.items()}


def _starting_point(config: Occ3DCameraConfig, dataset: Occ3DCameraDataset, out: Path,
                    resume: bool) -> tuple[Occ3DCameraConfig, dict | None]:
    """(the run's config, the checkpoint to continue or None): with ``resume`` and a checkpoint, its
    model, data and optimiser settings and the ``train`` limits given now; otherwise ``config``
    with the class weights of ``train.class_balance``."""
    from cam4docc.models.weights_file import load_weights_file

    checkpoint = None
    if resume and (out / CHECKPOINT).is_file():
        checkpoint = load_weights_file(out / CHECKPOINT, "camera-track checkpoint")
        config = dataclasses.replace(camera_config_from_mapping(checkpoint["config"], str(out / CHECKPOINT)),
                                     train=config.train)
    elif config.train.class_balance is not None:
        config.model.loss.class_weights = tuple(model_label_weights(dataset, config.train.class_balance))
    if not dataset.has_depth() and config.model.loss.depth_weight > 0:
        raise ValueError(f"{dataset.root.root}: its index records no LIDAR_TOP sweeps (built before they were); "
                         "rebuild it, or train without depth: model.loss.depth_weight=0 model.semantic=none")
    return config, checkpoint


def train_camera(config: Occ3DCameraConfig, root, out: str | os.PathLike, resume: bool = False,
                 progress=None) -> tuple[torch.nn.Module, np.ndarray, dict[str, Any]]:
    """Train the camera-track OCFNet on ``config.train.split`` of ``root`` (a path or
    ``io.occ3d_root.Occ3DRoot``); returns (model in eval mode, the train windows' ``height_profile``
    (``18 x 16``, stored in the checkpoint: how forecasts are decoded to 0.4 m), the result also
    written to ``OUT/result.json``). ``progress(message)`` is called every ``log_every_n_steps``."""
    from cam4docc.engine.module import recompute_batch_norm_statistics
    from cam4docc.io.atomic import atomic_path, atomic_write_json

    out = Path(out)
    tc, optim = config.train, config.optim
    device = resolve_device(tc.device)
    torch.manual_seed(tc.seed)
    dataset = Occ3DCameraDataset(root, tc.split, config.input_spec(), config.data, train=True)
    if not len(dataset):
        raise ValueError(f"{dataset.root.root}: no windows in split {tc.split!r}")
    config, checkpoint = _starting_point(config, dataset, out, resume)
    model, loss = build_camera_model(config)
    model, loss = model.to(device), loss.to(device)
    windows = list(dict.fromkeys(dataset.sequence_ids))
    profile = (np.asarray(checkpoint["height_profile"], np.float32) if checkpoint is not None else
               height_profile(dataset.root, windows, config.model.voxel_factor, config.data.block_rule))
    optimiser = make_optimiser(model, optim)
    base_lrs = [g["lr"] for g in optimiser.param_groups]
    step, elapsed, losses = 0, 0.0, []
    if checkpoint is not None:
        model.load_state_dict(checkpoint["model"], strict=True)
        optimiser.load_state_dict(checkpoint["optimiser"])
        step, elapsed, losses = int(checkpoint["step"]), float(checkpoint["elapsed_s"]), list(checkpoint["losses"])
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, out / "config.yaml")
    generator = torch.Generator().manual_seed(tc.seed + step)
    loader = torch.utils.data.DataLoader(dataset, batch_size=config.data.batch_size, shuffle=True,
                                         num_workers=config.data.workers, collate_fn=collate, generator=generator)

    def save() -> None:
        state = {"model": model.state_dict(), "optimiser": optimiser.state_dict(), "step": step,
                 "elapsed_s": elapsed, "losses": losses, "config": to_dict(config),
                 "height_profile": profile.round(4).tolist()}
        with atomic_path(out / CHECKPOINT) as tmp:
            torch.save(state, tmp)

    def done() -> bool:
        return ((tc.max_steps is not None and step >= tc.max_steps)
                or (tc.max_minutes is not None and elapsed >= 60 * tc.max_minutes))

    started = time.perf_counter() - elapsed
    model.train()
    while not done():
        for batch in loader:
            progress_share = max(step / tc.max_steps if tc.max_steps else 0.0,
                                 elapsed / (60 * tc.max_minutes) if tc.max_minutes else 0.0)
            factor = _learning_rate_factor(step, progress_share, optim)
            for group, base in zip(optimiser.param_groups, base_lrs):
                group["lr"] = base * factor
            losses.append(train_step(model, loss, optimiser, _to(batch, device), optim.grad_clip, step))
            step += 1
            elapsed = time.perf_counter() - started
            if progress is not None and step % max(1, tc.log_every_n_steps) == 0:
                progress(f"step {step} {elapsed:.0f} s: " + " ".join(f"{k} {v:.3f}" for k, v in losses[-1].items()))
            if tc.checkpoint_every_n_steps and step % tc.checkpoint_every_n_steps == 0:
                save()
            if done():
                break
    if tc.precise_bn_batches:
        batches = (_to(b, device) for _, b in zip(range(tc.precise_bn_batches), loader))
        recompute_batch_norm_statistics(model, batches, model)
    save()
    result = {"status": "finished", "steps": step, "seconds": round(elapsed, 1), "windows": len(dataset),
              "device": device, "depth_targets": dataset.has_depth(), "checkpoint": str(out / CHECKPOINT),
              "class_weights": list(config.model.loss.class_weights),
              "first_losses": losses[:5], "last_losses": losses[-5:]}
    atomic_write_json(out / "result.json", result)
    return model.eval(), profile, result


# --------------------------------------------------------------------------- cam4docc train --protocol occ3d
EXAMPLE = ("cam4docc train --protocol occ3d --data built_occ3d --out runs/camera train.max_minutes=30 "
           "(then cam4docc predict --protocol occ3d --ckpt runs/camera/checkpoints/last.pt ...)")


def add_arguments(parser) -> None:
    from cam4docc.arguments import add_data, add_overrides

    parser.add_argument("--protocol", choices=("occ3d",), required=True,
                        help="occ3d: the Occ3D protocol's camera track (docs/occ3d.md, 'The camera track')")
    parser.add_argument("--config", default=PRESET, help=f"camera-track preset or YAML (default {PRESET})")
    add_data(parser, "built Occ3D root (cam4docc build --protocol occ3d)")
    parser.add_argument("--out", required=True, help="run folder (config.yaml, checkpoints/last.pt, result.json)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/last.pt")
    add_overrides(parser, [f.name for f in dataclasses.fields(Occ3DCameraConfig)], "train.max_minutes=30")


def run(args) -> int:
    from cam4docc.errors import UserError
    from cam4docc.io.occ3d import Occ3DFormatError
    from cam4docc.io.occ3d_root import Occ3DRoot

    config = load_camera_config(args.config, args.overrides)
    try:
        _, _, result = train_camera(config, Occ3DRoot(args.data), args.out, resume=args.resume,
                                    progress=lambda line: print(line, flush=True))
    except (Occ3DFormatError, ValueError) as error:  # ValueError: DataError and the loss's input errors
        raise UserError(str(error)) from error
    print(f"{result['status']}: {result['steps']} steps in {result['seconds']:.0f} s on {result['windows']} windows; "
          f"checkpoint {result['checkpoint']}")
    return 0
