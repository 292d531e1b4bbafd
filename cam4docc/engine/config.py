"""``ExperimentConfig``: everything one training run needs (``cam4docc/configs/ocfnet/*.yaml``).

A preset ``base:``-s a model preset (``cam4docc/configs/models/*.yaml``, top-level ``model:``) and adds
``task``, ``data:``, ``optim:`` and ``trainer:``. ``model.num_classes`` is derived from the
task and ``data.gmo_classes`` (2 for tasks 1/2, 3 for tasks 3/4; 9 and 10 with eight GMO
classes); writing another value is an error.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Literal

from cam4docc.config import ConfigError
from cam4docc.data.config import DataConfig
from cam4docc.data.dataset import InputSpec
from cam4docc.models.config import LossConfig, ModelConfig
from cam4docc.tasks import GMO, TASKS, Task, get_task


@dataclasses.dataclass
class OptimConfig:
    """AdamW with a linear warm-up then a cosine decay to ``min_lr_ratio`` x lr (per step)."""

    lr: float = 3e-4
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    backbone_lr_multiplier: float = 0.1  # the image encoder's trunk learns 10 x slower
    backbone_prefix: str = "image_encoder.trunk"  # parameter-name prefix of that trunk
    warmup_steps: int = 500
    warmup_start_ratio: float = 1e-3  # lr at step 0, relative
    min_lr_ratio: float = 1e-3  # lr at the end of the cosine, relative
    grad_clip: float | None = 35.0  # max global gradient norm; None: no clipping

    def __post_init__(self) -> None:
        if self.lr <= 0 or self.weight_decay < 0 or self.backbone_lr_multiplier < 0:
            raise ConfigError("optim: lr must be > 0, weight_decay and backbone_lr_multiplier >= 0")
        if self.warmup_steps < 0:
            raise ConfigError(f"optim.warmup_steps: must be >= 0, got {self.warmup_steps}")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ConfigError(f"optim.grad_clip: must be > 0 or null, got {self.grad_clip}")


@dataclasses.dataclass
class TrainerConfig:
    """The Lightning Trainer and the run's bookkeeping."""

    max_epochs: int = 15
    max_steps: int = -1  # -1: no step limit
    max_minutes: float | None = None  # wall-clock budget; training stops cleanly after it
    precision: Literal["32", "bf16-mixed", "16-mixed", "64"] = "32"
    accelerator: str = "auto"  # "cpu", "gpu", "auto"
    devices: int | str = "auto"  # GPUs per node (or "auto")
    num_nodes: int = 1
    strategy: str = "auto"  # "ddp" across GPUs / nodes; "auto" picks it when devices > 1
    accumulate: int = 1  # gradient accumulation (batches per optimizer step)
    logger: Literal["tensorboard", "csv"] = "csv"
    log_every_n_steps: int = 10
    val_every_n_epochs: int = 1
    limit_val_batches: int | float = 1.0  # int: that many batches; float: that fraction
    nonfinite: Literal["stop", "skip"] = "stop"  # a NaN / inf loss stops the run, or skips the batch
    # Recompute BatchNorm statistics over this many training batches at the end of each
    # epoch ("precise BN"; 0 = off). Helps small data sets and batch 1, where the running
    # statistics lag the weights.
    precise_bn_batches: int = 0
    # BatchNorm statistics over the whole batch of every process (torch's SyncBatchNorm, GPUs
    # only), as the reference trains: with one sample per GPU, plain BatchNorm sees one volume.
    sync_batchnorm: bool = False
    # Checkpoints: OUT/checkpoints/last.ckpt every this many optimizer steps (0: never mid-epoch)
    # and after every epoch's last batch, plus the `keep` best epochs by val/total (-1: every epoch).
    checkpoint_every_n_steps: int = 100
    keep: int = 1
    seed: int = 0
    deterministic: bool = False
    progress_bar: bool = True

    def __post_init__(self) -> None:
        if self.max_minutes is not None and self.max_minutes <= 0:
            raise ConfigError(f"trainer.max_minutes: must be > 0, got {self.max_minutes}")
        if self.precise_bn_batches < 0:
            raise ConfigError(f"trainer.precise_bn_batches: must be >= 0, got {self.precise_bn_batches}")
        if self.checkpoint_every_n_steps < 0 or self.keep < -1:
            raise ConfigError("trainer.checkpoint_every_n_steps must be >= 0 and trainer.keep >= -1")
        if self.accumulate < 1 or self.num_nodes < 1:
            raise ConfigError("trainer.accumulate and trainer.num_nodes must be >= 1")
        if self.sync_batchnorm and self.accelerator == "cpu":
            raise ConfigError(
                "trainer.sync_batchnorm: torch's SyncBatchNorm runs on GPUs only; on CPUs set it to false "
                "(with one sample per process, model.norm_3d=instance avoids BatchNorm's batch-of-one statistics)"
            )
        if self.nonfinite == "skip" and self.precision == "16-mixed":
            raise ConfigError(
                "trainer.nonfinite=skip needs precision 32 or bf16-mixed: with 16-mixed, the gradient "
                "scaler already skips steps whose gradients are not finite"
            )


@dataclasses.dataclass
class ExperimentConfig:
    task: int = 1
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    trainer: TrainerConfig = dataclasses.field(default_factory=TrainerConfig)

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ConfigError(f"task: must be one of {tuple(TASKS)}, got {self.task}")

    def input_spec(self) -> InputSpec:
        """What the data loader must produce for this model."""
        m = self.model
        return InputSpec(tuple(m.image_size), tuple(m.cameras), m.num_past, m.num_future, m.voxel_factor)


def load_experiment(path: str | os.PathLike | None, overrides: list[str] | None = None) -> ExperimentConfig:
    """Defaults <- preset / YAML <- ``key.sub=value`` overrides, with ``model.num_classes``
    derived from the task."""
    from cam4docc.config import merge_dicts, parse_overrides, read_yaml, resolve_config_path

    data = read_yaml(resolve_config_path(path)) if path is not None else {}
    override = parse_overrides(overrides)
    _check_sections(data, str(path))
    _check_sections(override, "override")
    task = override.get("task", data.get("task", 1))
    gmo_classes = (override.get("data") or {}).get("gmo_classes", (data.get("data") or {}).get("gmo_classes", "one"))
    asked = (override.get("model") or {}).get("num_classes")
    expected = _num_classes(task, gmo_classes)
    if asked is not None and expected is not None and asked != expected:
        raise ConfigError(
            f"model.num_classes: task {task} has {expected} classes, got {asked} "
            "(leave it out: it follows the task and data.gmo_classes)"
        )
    data = merge_dicts(data, override)
    (data.setdefault("model", {}) or {}).pop("num_classes", None)  # presets' value is a default
    return from_mapping(data)


def _num_classes(task, gmo_classes) -> int | None:
    """Classes a model of ``task`` predicts with ``gmo_classes`` (``cam4docc.tasks``), None for
    a task or mode that is not one (reported where it is read)."""
    try:
        return get_task(task, gmo_classes).num_classes
    except ValueError:
        return None


def _spread_over_categories(model: dict, task: Task) -> dict:
    """``model.loss.class_weights`` and ``model.occupancy_prior`` given per kind (free, GMO, GSO:
    the defaults' and every one-class preset's layout) for a model of the eight GMO categories:
    each category takes GMO's weight and an equal share of GMO's prior frequency, so that an
    eight-class run starts from the one-class recipe. Lists with an entry per class stay as they are."""
    kinds = task.kinds
    model = dict(model)
    loss = dict(model.get("loss") or {})
    weights = list(loss.get("class_weights", LossConfig().class_weights))
    if max(kinds) < len(weights) < len(kinds):
        loss["class_weights"] = [weights[kind] for kind in kinds]
        model["loss"] = loss
    prior = model.get("occupancy_prior")
    if prior is not None and max(kinds) < len(prior) < len(kinds):
        categories = len(task.gmo_class_ids)
        model["occupancy_prior"] = [prior[kind] / (categories if kind == GMO else 1) for kind in kinds]
    return model


def _check_sections(data: dict, origin: str) -> None:
    """ConfigError when a section (``trainer``, ``model``, ...) is given a value, not options."""
    for field in dataclasses.fields(ExperimentConfig):
        value = data.get(field.name)
        if field.name != "task" and value is not None and not isinstance(value, dict):
            raise ConfigError(f"{origin}: {field.name} is a section of options ({field.name}.KEY=VALUE), "
                              f"not a value ({value!r})")


def from_mapping(data: dict) -> ExperimentConfig:
    """An ExperimentConfig from a nested mapping (a YAML file's or a checkpoint's)."""
    from cam4docc.config import from_dict

    _check_sections(data, "config")
    data = dict(data)
    task = data.get("task", 1)
    if task not in TASKS:
        raise ConfigError(f"task: must be one of {tuple(TASKS)}, got {task!r}")
    model = dict(data.get("model") or {})
    gmo_classes = (data.get("data") or {}).get("gmo_classes", "one")
    expected = _num_classes(task, gmo_classes)
    if expected is None:
        raise ConfigError(f"data.gmo_classes: must be 'one' or 'eight', got {gmo_classes!r}")
    if model.get("num_classes", expected) != expected:
        raise ConfigError(
            f"model.num_classes: task {task} has {expected} classes, got {model['num_classes']} "
            "(leave it out: it follows the task and data.gmo_classes)"
        )
    model["num_classes"] = expected
    if gmo_classes == "eight":
        model = _spread_over_categories(model, get_task(task, "eight"))
    data["model"] = model
    trainer = dict(data.get("trainer") or {})
    if isinstance(trainer.get("precision"), int):  # YAML reads `precision: 32` as a number
        trainer["precision"] = str(trainer["precision"])
    data["trainer"] = trainer
    return from_dict(ExperimentConfig, data)
