"""A torch Dataset over a built Cam4DOcc root: camera images + geometry + targets per sequence.

One item is one sequence (see the batch contract in ``collate``). The dataset holds only
paths and numbers, so it pickles cheaply into DataLoader worker processes.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from cam4docc import io
from cam4docc.data.config import DataConfig, DataError
from cam4docc.data.images import apply_transform, choose_transform, load_image
from cam4docc.data.targets import depth_image, downsample_flow, downsample_labels, read_lidar_points
from cam4docc.geometry import invert_transform, transform_to_pose_vector
from cam4docc.io.paths import safe_child
from cam4docc.tasks import LABEL_CLASSES, TASKS, get_task, gmo_classes_of


@dataclasses.dataclass(frozen=True)
class InputSpec:
    """What the model consumes (taken from its ModelConfig by the engine).

    image_size (H, W) pixels; cameras: channel names in model order; voxel_factor: model voxel
    = voxel_factor built voxels per axis."""

    image_size: tuple[int, int]
    cameras: tuple[str, ...]
    num_past: int
    num_future: int
    voxel_factor: int


def select_subset(sequence_ids: Sequence[str], fraction: float, mode: str) -> list[str]:
    """Keep ``fraction`` of the (sorted) sequence ids: ``uniform`` keeps every k-th one,
    k = round(1 / fraction), starting with the first; ``first`` keeps the leading ones."""
    ids = list(sequence_ids)
    if fraction >= 1.0 or not ids:
        return ids
    if mode == "uniform":
        return ids[:: max(1, int(round(1.0 / fraction)))]
    if mode == "first":
        return ids[: max(1, int(round(len(ids) * fraction)))]
    raise ValueError(f"subset mode must be 'uniform' or 'first', got {mode!r}")


class CachingDataset(torch.utils.data.Dataset):
    """A dataset that keeps decoded data per key when ``self.config.cache`` (``DataConfig.cache``)
    is on, in ``self._cache`` (set by the subclass's ``__init__``)."""

    config: DataConfig
    _cache: dict[Any, Any]

    def _cached(self, key: Any, compute: Any) -> Any:
        """``compute()``, kept for the next call with ``key`` when ``DataConfig.cache`` is on."""
        if not self.config.cache:
            return compute()
        if key not in self._cache:
            self._cache[key] = compute()
        return self._cache[key]


class OccupancyDataset(CachingDataset):
    """Sequences of one split of a built root, as model inputs and targets.

    ``train=True`` applies the configured augmentation (``DataConfig.augment``) and the
    training subset (``DataConfig.subset_fraction``)."""

    def __init__(
        self,
        root: str | os.PathLike,
        split: str,
        task: int,
        spec: InputSpec,
        config: DataConfig | None = None,
        train: bool = False,
        sequence_ids: Sequence[str] | None = None,
    ):
        self.root = Path(root)
        self.split, self.task, self.spec = split, int(task), spec
        self.config = config or DataConfig()
        self.train = train
        self.index = io.read_index(self.root)
        if task not in TASKS:
            raise DataError(f"task must be one of {tuple(TASKS)}, got {task}")
        if TASKS[task].fine and not self.index.has_fine:
            raise DataError(f"{self.root}: task {task} needs fine-grained labels, but the root was built without them")
        if self.config.gmo_classes == "eight" and gmo_classes_of(self.index.options) != "eight":
            raise DataError(f"{self.root}: data.gmo_classes=eight needs a root built with build.gmo_classes=eight; "
                            "this one has one GMO class")
        if (self.index.num_past, self.index.num_future) != (spec.num_past, spec.num_future):
            raise DataError(
                f"{self.root}: built with Np={self.index.num_past}, Nf={self.index.num_future}, but the model "
                f"expects Np={spec.num_past}, Nf={spec.num_future}"
            )
        self.grid = self.index.grid
        self.model_grid = self.grid.coarsen(spec.voxel_factor)
        self.dataroot = Path(self.config.dataroot or self.index.dataroot)
        if not self.dataroot.is_absolute() and self.config.dataroot is None:
            self.dataroot = self.root / self.dataroot  # a relative index dataroot is relative to the root
        if sequence_ids is None:
            sequence_ids = io.list_sequences(self.root, split)
            if train:
                sequence_ids = select_subset(sequence_ids, self.config.subset_fraction, self.config.subset_mode)
            if self.config.max_sequences is not None:
                sequence_ids = sequence_ids[: self.config.max_sequences]
            if train:
                sequence_ids = list(sequence_ids) * self.config.repeat
        self.sequence_ids = list(sequence_ids)
        self._cache: dict[Any, Any] = {}  # DataConfig.cache: (kind, key) -> decoded data

    def __len__(self) -> int:
        return len(self.sequence_ids)

    # ----------------------------------------------------------------------- one item
    def __getitem__(self, item: int) -> dict[str, Any]:
        sequence_id = self.sequence_ids[item]
        meta = io.read_meta(self.root, sequence_id)
        frames = self._input_frames(meta)
        rng = None
        if self.train and self.config.augment:
            # torch's RNG is seeded per worker and per epoch by the DataLoader, so draws differ
            # between workers and epochs while a run stays reproducible under a fixed seed.
            rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, (1,)).item()))
        images, intrinsics, lidar_from_camera = [], [], []
        transforms = {}
        for frame in frames:
            cameras = self._cameras(frame, sequence_id)
            frame_images, frame_k, frame_e = [], [], []
            for camera in cameras:
                if camera.channel not in transforms:
                    transforms[camera.channel] = choose_transform(
                        (camera.height, camera.width), self.spec.image_size, rng, self.config.resize_jitter
                    )
                transform = transforms[camera.channel]
                image = self._cached(
                    ("image", camera.path),
                    lambda: load_image(
                        safe_child(self.dataroot, camera.path, f"{sequence_id}: camera file"),
                        (camera.height, camera.width),
                    ),
                )
                frame_images.append(apply_transform(image, transform, self.config.mean, self.config.std))
                frame_k.append(transform.intrinsic_matrix() @ np.asarray(camera.intrinsic, np.float64))
                frame_e.append(np.asarray(camera.lidar_from_camera, np.float64))
            images.append(torch.stack(frame_images))
            intrinsics.append(np.stack(frame_k))
            lidar_from_camera.append(np.stack(frame_e))
        present_from_lidar = np.stack([np.asarray(f.present_from_lidar, np.float64) for f in frames])
        geometry = (np.stack(intrinsics), np.stack(lidar_from_camera), present_from_lidar)
        if not all(np.all(np.isfinite(values)) for values in geometry):  # NaN would reach every voxel feature
            raise DataError(f"sequence {sequence_id!r}: non-finite poses or camera calibration in its metadata")
        ego_from_lidar = self._ego_from_lidar(frames, sequence_id)
        relative = np.zeros((len(frames), 6))
        for t in range(1, len(frames)):
            previous_from_current = invert_transform(present_from_lidar[t - 1]) @ present_from_lidar[t]
            relative[t] = transform_to_pose_vector(previous_from_current)
        sample: dict[str, Any] = {
            "sequence_id": sequence_id,
            "images": torch.stack(images),
            "intrinsics": torch.from_numpy(np.stack(intrinsics)).float(),
            "lidar_from_camera": torch.from_numpy(np.stack(lidar_from_camera)).float(),
            "present_from_lidar": torch.from_numpy(present_from_lidar).float(),
            "relative_pose": torch.from_numpy(relative).float(),
        }
        if ego_from_lidar is not None:
            sample["ego_from_lidar"] = torch.from_numpy(ego_from_lidar).float()
        if self.config.depth_targets:
            sample["depth"] = self._depth(frames[-1], intrinsics[-1], lidar_from_camera[-1])
        sample.update(self._cached(("targets", sequence_id), lambda: self._targets(sequence_id)))
        return sample

    def _input_frames(self, meta: io.SequenceMeta) -> list[io.FrameMeta]:
        by_t = {frame.t: frame for frame in meta.frames}
        wanted = range(-self.spec.num_past, 1)
        missing = [t for t in wanted if t not in by_t]
        if missing:
            raise DataError(f"sequence {meta.sequence_id!r}: metadata has no input frame(s) t = {missing}")
        return [by_t[t] for t in wanted]

    def _ego_from_lidar(self, frames: list[io.FrameMeta], sequence_id: str) -> np.ndarray | None:
        """``T_in x 4 x 4`` float64 the input frames' LiDAR calibrations (ego <- LIDAR_TOP), or None
        for a root built before they were stored (the model then uses its configured one)."""
        stored = [frame.ego_from_lidar for frame in frames]
        if all(value is None for value in stored):
            return None
        try:
            matrices = np.stack([np.asarray(value, np.float64) for value in stored])
        except (TypeError, ValueError) as error:
            raise DataError(f"sequence {sequence_id!r}: ego_from_lidar missing in some frames or malformed "
                            f"({error})") from error
        if matrices.shape[1:] != (4, 4) or not np.all(np.isfinite(matrices)):
            raise DataError(f"sequence {sequence_id!r}: ego_from_lidar must be finite 4 x 4 matrices, got "
                            f"shape {matrices.shape[1:]}")
        return matrices

    def _cameras(self, frame: io.FrameMeta, sequence_id: str) -> list[io.CameraMeta]:
        by_channel = {camera.channel: camera for camera in frame.cameras}
        missing = [c for c in self.spec.cameras if c not in by_channel]
        if missing:
            raise DataError(
                f"sequence {sequence_id!r} frame t={frame.t}: no camera(s) {missing} (has {sorted(by_channel)})"
            )
        return [by_channel[c] for c in self.spec.cameras]

    def _depth(self, frame: io.FrameMeta, intrinsics: np.ndarray, lidar_from_camera: np.ndarray) -> torch.Tensor:
        points = self._cached(("lidar", frame.lidar_path), lambda: read_lidar_points(
            safe_child(self.dataroot, frame.lidar_path, f"sample {frame.sample_token}: LiDAR file")))
        maps = [
            depth_image(points, extrinsic, intrinsic, self.spec.image_size, self.config.min_depth)
            for intrinsic, extrinsic in zip(intrinsics, lidar_from_camera)
        ]
        return torch.from_numpy(np.stack(maps))

    def _targets(self, sequence_id: str) -> dict[str, torch.Tensor]:
        labels = io.SequenceLabels(self.root, sequence_id)
        gmo_classes = self.config.gmo_classes
        sparse = labels.sparse_labels(self.task, gmo_classes)
        factor = self.spec.voxel_factor
        coarse = downsample_labels(sparse, self.grid, factor, self.config.block_rule, tuple(LABEL_CLASSES[gmo_classes]))
        flow = downsample_flow(labels.flow(self.task), self.grid, factor)
        targets = {
            "labels": torch.from_numpy(coarse.astype(np.int64)),
            "flow": torch.from_numpy(flow),
            "flow_mask": torch.from_numpy(np.isin(coarse, get_task(self.task, gmo_classes).gmo_class_ids)),
        }
        if self.config.full_resolution_labels:
            targets["labels_full"] = torch.from_numpy(sparse.to_dense("label", np.uint8, io.FREE))
        return targets


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Items -> one batch. Tensors gain a leading batch dimension B; ``sequence_id`` becomes
    a list of B strings. Keys and shapes (T_in = Np + 1, N cameras, model grid X' Y' Z')::

        images             B x T_in x N x 3 x H x W    float32, normalised
        intrinsics         B x T_in x N x 3 x 3        pixels, after resize/crop
        lidar_from_camera  B x T_in x N x 4 x 4        that frame's LIDAR_TOP <- camera, metres
        present_from_lidar B x T_in x 4 x 4            present LIDAR_TOP <- frame-t LIDAR_TOP
        relative_pose      B x T_in x 6                frame t in frame t-1 (m, rad); 0 at t=-Np
        ego_from_lidar     B x T_in x 4 x 4            that frame's ego <- LIDAR_TOP (the LiDAR
                                                       calibration, metres); absent for a root
                                                       built without it (docs/format.md)
        depth              B x N x H x W               t = 0 LiDAR depth, metres, 0 = no point
        labels             B x (Nf+1) x X' x Y' x Z'   int64 class ids (data.gmo_classes), 255 ignore
        flow               B x (Nf+1) x 3 x X' x Y' x Z'  model-voxel units
        flow_mask          B x (Nf+1) x X' x Y' x Z'   bool
        labels_full        B x (Nf+1) x X x Y x Z      uint8 (only when asked)
    """
    if not samples:
        raise ValueError("collate: empty batch")
    batch: dict[str, Any] = {"sequence_id": [s["sequence_id"] for s in samples]}
    for key in samples[0]:
        if key != "sequence_id":
            batch[key] = torch.stack([s[key] for s in samples])
    return batch
