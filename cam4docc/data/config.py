"""Configuration of the data loader (``data:`` section of an experiment preset)."""

from __future__ import annotations

import dataclasses
from typing import Literal


class DataError(ValueError):
    """Input data (a camera image, a point cloud, a built sequence) is missing or malformed;
    the message names the file or sequence."""


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass
class DataConfig:
    """How built sequences become model batches.

    Images are resized so that they cover ``model.image_size`` (the larger of the two
    scale factors), then cropped: horizontally centred and vertically keeping the bottom
    (the top of a driving image is sky). With ``augment`` on (training only), the scale is
    multiplied by ``1 + u``, ``u ~ U(resize_jitter)``, and the horizontal crop offset is
    drawn uniformly: the resize jitter of the reference implementation (-0.06, 0.11). The
    same draw is used for one camera at every input frame, so motion between frames stays
    geometric. Intrinsics follow the resize and crop exactly.
    """

    dataroot: str | None = None  # where camera images / point clouds are; None: the built index's
    train_split: str = "train"
    val_split: str = "val"
    batch_size: int = 1  # per process (per GPU)
    workers: int = 4  # DataLoader worker processes
    augment: bool = True  # training-time resize jitter + random horizontal crop
    resize_jitter: tuple[float, float] = (-0.06, 0.11)  # relative scale change, U(lo, hi)
    mean: tuple[float, float, float] = IMAGENET_MEAN  # of RGB in [0, 1]
    std: tuple[float, float, float] = IMAGENET_STD
    depth_targets: bool = True  # t = 0 LiDAR depth per camera
    min_depth: float = 0.5  # metres; closer LiDAR points (the ego car's own body) are dropped
    full_resolution_labels: bool = False  # also return labels at the built grid (memory!)
    # How built voxels become the model's coarser labels (cam4docc.data.targets): "occupied"
    # (a block with non-free voxels takes their most frequent class: the reference's rule) or
    # "majority" (the block's most frequent class; ambiguous blocks ignored).
    block_rule: Literal["occupied", "majority"] = "occupied"
    # Training subset: keep a fraction of the training sequences. "uniform" keeps every
    # k-th sequence (k = round(1 / fraction)): the paper's OCFNet uses a uniform 1/6, while
    # OCFNet-dagger uses all. "first" keeps the first fraction (what the reference code does).
    subset_fraction: float = 1.0
    subset_mode: Literal["uniform", "first"] = "uniform"
    max_sequences: int | None = None  # cap per split after the subset (smoke tests, demos)
    repeat: int = 1  # training epochs visit every sequence this many times (tiny data sets)
    # Keep each sequence's deterministic parts (decoded camera images, model-resolution targets)
    # in memory after their first read, per DataLoader worker (workers persist across epochs),
    # so later epochs cost only augmentation + the model step. For small data sets (the demo):
    # about 10 MB per sequence per worker at the tiny size.
    cache: bool = False
    # GMO as one class (V1.1) or as its eight categories (V1.2: a root built with
    # build.gmo_classes=eight); the model then predicts 9 classes (10 with GSO, tasks 3 and 4).
    gmo_classes: Literal["one", "eight"] = "one"

    def __post_init__(self) -> None:
        from cam4docc.config import ConfigError

        if not 0.0 < self.subset_fraction <= 1.0:
            raise ConfigError(f"data.subset_fraction: must be in (0, 1], got {self.subset_fraction}")
        if self.batch_size < 1:
            raise ConfigError(f"data.batch_size: must be >= 1, got {self.batch_size}")
        if self.repeat < 1:
            raise ConfigError(f"data.repeat: must be >= 1, got {self.repeat}")
        if self.workers < 0:
            raise ConfigError(f"data.workers: must be >= 0, got {self.workers}")
        lo, hi = self.resize_jitter
        if not -1.0 < lo <= hi:
            raise ConfigError(f"data.resize_jitter: need -1 < lo <= hi, got {self.resize_jitter}")
        if any(s <= 0 for s in self.std):
            raise ConfigError(f"data.std: must be positive, got {self.std}")
