"""Camera batches of the Occ3D protocol's camera track: the windows of a built Occ3D root in
OCFNet's batch contract (``cam4docc.models``, ``data.dataset.collate``).

Frames. The model's grid is the Occ3D grid (``occ3d.GRID``) in the *present* key frame's ego
frame (the ego pose at its LIDAR_TOP timestamp), coarsened by ``voxel_factor``. So the batch keys
the contract calls ``lidar_from_camera`` and ``present_from_lidar`` are, here:

- ``lidar_from_camera`` (T_in x N x 4 x 4): frame t's ego frame <- camera, through the image's own
  ego pose (the car moves between the LiDAR sweep and the exposure), metres;
- ``present_from_lidar`` (T_in x 4 x 4): the present ego frame <- frame t's ego frame.

The input frames are the window's last ``num_past + 1`` key frames up to the present (the
protocol gives 5: the present and 4 before it).

Targets (``labels``, (Nf + 1) x X' x Y' x Z' int64): the labels of key frames t = 0..Nf moved
into the present frame (``io.occ3d.move_to_frame``; ``UNKNOWN`` = 255 where the present grid
leaves frame t's grid), as *model class ids* (``to_model_ids``: 0 free, Occ3D label c -> c + 1),
then coarsened by ``voxel_factor`` with ``DataConfig.block_rule`` (``data.targets``; with the
``occupied`` rule a block whose commonest non-free value is unknown is 255). Free is model
class 0 because the model and its loss take class 0 as the free / background class (its
occupancy prior, the binary IoU of the engine). Flow targets are zero with ``flow_mask`` false
(no flow loss: Occ3D has no flow). ``depth`` (N x H x W, metres) is the present key frame's
LIDAR_TOP sweep projected into the cameras, when the root records the sweep
(``Occ3DRoot.lidar``) and ``DataConfig.depth_targets`` is on.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from cam4docc import geometry as geo
from cam4docc import occ3d
from cam4docc.data.config import DataConfig, DataError
from cam4docc.data.dataset import CachingDataset, InputSpec
from cam4docc.data.images import apply_transform, choose_transform, load_image
from cam4docc.data.targets import block_counts, depth_image, mode_from_counts, occupied_from_counts, read_lidar_points
from cam4docc.io.occ3d import move_to_frame
from cam4docc.io.occ3d_root import Occ3DRoot
from cam4docc.io.paths import safe_child

#: A voxel whose label is not known (outside the frame's grid), as the loss ignores it.
UNKNOWN = 255
#: Model class ids: 0 free, then the 17 Occ3D labels 0..16 as 1..17.
NUM_MODEL_CLASSES = occ3d.NUM_LABELS
_TO_MODEL = np.full(256, UNKNOWN, np.uint8)
_TO_MODEL[:occ3d.FREE] = np.arange(1, occ3d.FREE + 1)
_TO_MODEL[occ3d.FREE] = 0
_TO_OCC3D = np.full(256, occ3d.FREE, np.uint8)
_TO_OCC3D[1:NUM_MODEL_CLASSES] = np.arange(occ3d.FREE)
_TO_OCC3D[0] = occ3d.FREE


def to_model_ids(labels: np.ndarray) -> np.ndarray:
    """Occ3D labels (0..16, 17 free, 255 unknown; any shape) -> model class ids uint8 (0 free,
    label c -> c + 1, 255 unknown)."""
    return _TO_MODEL[np.asarray(labels, np.uint8)]


def to_occ3d_labels(classes: np.ndarray) -> np.ndarray:
    """Model class ids (0..17; any shape) -> Occ3D labels uint8 (0 -> 17 free, c -> c - 1)."""
    return _TO_OCC3D[np.asarray(classes, np.uint8)]


def coarsen_classes(classes: np.ndarray, factor: int, rule: str = "occupied") -> np.ndarray:
    """Model class ids ``X x Y x Z`` (uint8, 255 unknown) on ``occ3d.GRID`` -> ``X/f x Y/f x Z/f``
    uint8 by block ``rule`` (``data.targets``: ``occupied`` or ``majority``)."""
    rules = {"occupied": occupied_from_counts, "majority": mode_from_counts}
    if rule not in rules:
        raise ValueError(f"block rule must be one of {tuple(rules)}, got {rule!r}")
    flat = np.flatnonzero(classes.reshape(-1) != 0)
    kinds = tuple(range(1, NUM_MODEL_CLASSES))
    counts = block_counts(occ3d.GRID, flat, classes.reshape(-1)[flat], factor, kinds)
    return rules[rule](counts, kinds).reshape(occ3d.GRID.coarsen(factor).shape)


def height_profile(root: Occ3DRoot, sequence_ids: Sequence[str], factor: int, rule: str = "occupied") -> np.ndarray:
    """How each class fills the z layers of its model voxels: ``18 x Z`` float32 (Z = 16 layers of
    the Occ3D grid): of the full-resolution voxels at layer z under a model voxel of class c (the
    key frames of the windows, coarsened by ``coarsen_classes``; unknown blocks left out), the share that is class c. A
    model voxel of a ground class, 4 layers high at ``factor`` 4, holds the ground in one of them."""
    size = occ3d.SHAPE[2]
    hits, total = np.zeros(NUM_MODEL_CLASSES * size), np.zeros(NUM_MODEL_CLASSES * size)
    layer = np.broadcast_to(np.arange(size), occ3d.SHAPE).reshape(-1)
    for token in dict.fromkeys(t for sid in sequence_ids for t in root.frame_tokens(sid)):
        full = to_model_ids(root.frame(token).semantics)
        blocks = upsample_classes(coarsen_classes(full, factor, rule), factor).reshape(-1)
        known = blocks != UNKNOWN
        index = blocks[known].astype(np.int64) * size + layer[known]
        total += np.bincount(index, minlength=len(total))
        hits += np.bincount(index, weights=(full.reshape(-1)[known] == blocks[known]), minlength=len(hits))
    return (hits / np.maximum(total, 1)).reshape(NUM_MODEL_CLASSES, size).astype(np.float32)


def upsample_classes(classes: np.ndarray, factor: int) -> np.ndarray:
    """Model classes ``... x X' x Y' x Z'`` -> each repeated ``factor`` times along the last three axes."""
    for axis in (-3, -2, -1):
        classes = classes.repeat(factor, axis)
    return classes


def decode_classes(classes: np.ndarray, factor: int, profile: np.ndarray | None = None) -> np.ndarray:
    """Model classes ``X' x Y' x Z'`` -> full-resolution model classes ``X x Y x Z`` uint8: each
    model voxel repeated (nearest), and with a ``height_profile`` (``18 x Z``) only its layers where
    its class fills at least half the voxels, or fills most (its best layers), keep the class; the
    others are free. Without a profile: the repeat alone."""
    full = upsample_classes(np.asarray(classes, np.uint8), factor)
    if profile is None:
        return full
    blocks = np.asarray(profile, np.float32).reshape(NUM_MODEL_CLASSES, -1, factor)
    best = np.repeat(blocks.max(axis=2), factor, axis=1)  # 18 x Z: the best layer's share of its block
    layer = np.arange(full.shape[2])
    share = profile[full, layer]
    keep = (share >= 0.5) | (share >= best[full, layer] - 1e-6)
    return np.where(keep, full, np.uint8(0)).astype(np.uint8)


def present_targets(root: Occ3DRoot, sequence_id: str, num_future: int, factor: int,
                    rule: str = "occupied") -> np.ndarray:
    """The window's labels of t = 0..``num_future`` in the present ego frame as model class ids
    at model resolution: ``(Nf + 1) x X' x Y' x Z'`` uint8 (module docstring)."""
    tokens = root.frame_tokens(sequence_id)
    present = tokens[root.num_past - 1]
    frames = []
    for token in tokens[root.num_past - 1:root.num_past + num_future]:
        labels = root.frame(token).semantics
        if token != present:
            labels = move_to_frame(labels, root.target_from_frame(present, token), fill=UNKNOWN)
        frames.append(coarsen_classes(to_model_ids(labels), factor, rule))
    return np.stack(frames)


class Occ3DCameraDataset(CachingDataset):
    """The windows of ``split`` of a built Occ3D root as camera batches (``collate``'s keys;
    module docstring for the frames). ``train=True`` applies ``DataConfig.augment``."""

    def __init__(self, root: str | os.PathLike | Occ3DRoot, split: str | None, spec: InputSpec,
                 config: DataConfig | None = None, train: bool = False, sequence_ids: Sequence[str] | None = None):
        self.root = root if isinstance(root, Occ3DRoot) else Occ3DRoot(root)
        self.spec, self.config, self.train = spec, config or DataConfig(), train
        if spec.num_past + 1 > self.root.num_past or spec.num_future > self.root.num_future:
            raise DataError(f"{self.root.root}: windows of {self.root.num_past} input + {self.root.num_future} "
                            f"future key frames, the model needs {spec.num_past + 1} + {spec.num_future}")
        if occ3d.SHAPE[0] % spec.voxel_factor or occ3d.SHAPE[2] % spec.voxel_factor:
            raise DataError(f"model.voxel_factor={spec.voxel_factor} does not divide the Occ3D grid {occ3d.SHAPE}")
        self.dataroot = Path(self.config.dataroot) if self.config.dataroot else self.root.dataroot()
        self.sequence_ids = list(self.root.sequences(split) if sequence_ids is None else sequence_ids)
        if self.config.max_sequences is not None:
            self.sequence_ids = self.sequence_ids[:self.config.max_sequences]
        if train:
            self.sequence_ids = self.sequence_ids * self.config.repeat
        self._cache: dict[Any, Any] = {}

    def __len__(self) -> int:
        return len(self.sequence_ids)

    def input_tokens(self, sequence_id: str) -> list[str]:
        """The key frames the model reads, t = -Np..0 (the present the window's ``num_past``-th)."""
        tokens = self.root.frame_tokens(sequence_id)
        return tokens[self.root.num_past - 1 - self.spec.num_past:self.root.num_past]

    def __getitem__(self, item: int) -> dict[str, Any]:
        sequence_id = self.sequence_ids[item]
        tokens = self.input_tokens(sequence_id)
        present = tokens[-1]
        rng = None
        if self.train and self.config.augment:  # torch's RNG: seeded per worker and epoch by the DataLoader
            rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, (1,)).item()))
        transforms, images, intrinsics, ego_from_camera = {}, [], [], []
        for token in tokens:
            cameras = {camera["channel"]: camera for camera in self.root.cameras(token)}
            missing = [c for c in self.spec.cameras if c not in cameras]
            if missing:
                raise DataError(f"{self.root.root}: key frame {token} of window {sequence_id!r} has no camera(s) "
                                f"{missing} (has {sorted(cameras)})")
            frame_from_global = geo.invert_transform(self.root.global_from_ego(token))
            frame_images, frame_k, frame_e = [], [], []
            for channel in self.spec.cameras:
                camera = cameras[channel]
                size = (int(camera["height"]), int(camera["width"]))
                if channel not in transforms:
                    transforms[channel] = choose_transform(size, self.spec.image_size, rng, self.config.resize_jitter)
                image = self._cached(("image", camera["path"]), lambda: load_image(
                    safe_child(self.dataroot, camera["path"], f"{sequence_id}: camera file"), size))
                frame_images.append(apply_transform(image, transforms[channel], self.config.mean, self.config.std))
                frame_k.append(transforms[channel].intrinsic_matrix() @ np.asarray(camera["intrinsic"], np.float64))
                frame_e.append(geo.compose(frame_from_global, np.asarray(camera["global_from_ego"], np.float64),
                                           np.asarray(camera["ego_from_camera"], np.float64)))
            images.append(torch.stack(frame_images))
            intrinsics.append(np.stack(frame_k))
            ego_from_camera.append(np.stack(frame_e))
        present_from_frame = np.stack([self.root.target_from_frame(present, token) for token in tokens])
        if not all(np.all(np.isfinite(v)) for v in (np.stack(intrinsics), np.stack(ego_from_camera),
                                                    present_from_frame)):
            raise DataError(f"{self.root.root}: window {sequence_id!r}: non-finite poses or camera calibration")
        relative = np.zeros((len(tokens), 6))
        for t in range(1, len(tokens)):
            relative[t] = geo.transform_to_pose_vector(geo.invert_transform(present_from_frame[t - 1])
                                                       @ present_from_frame[t])
        sample: dict[str, Any] = {
            "sequence_id": sequence_id, "images": torch.stack(images),
            "intrinsics": torch.from_numpy(np.stack(intrinsics)).float(),
            "lidar_from_camera": torch.from_numpy(np.stack(ego_from_camera)).float(),
            "present_from_lidar": torch.from_numpy(present_from_frame).float(),
            "relative_pose": torch.from_numpy(relative).float()}
        if self.has_depth():
            sample["depth"] = self._depth(present, intrinsics[-1], ego_from_camera[-1])
        labels = self.targets(sequence_id)
        shape = labels.shape
        sample["labels"] = torch.from_numpy(labels.astype(np.int64))
        sample["flow"] = torch.zeros((shape[0], 3) + shape[1:])
        sample["flow_mask"] = torch.zeros(shape, dtype=torch.bool)
        return sample

    def targets(self, sequence_id: str) -> np.ndarray:
        """``present_targets`` of the window: ``(Nf + 1) x X' x Y' x Z'`` uint8 model class ids."""
        return self._cached(("targets", sequence_id), lambda: present_targets(
            self.root, sequence_id, self.spec.num_future, self.spec.voxel_factor, self.config.block_rule))

    def has_depth(self) -> bool:
        """Whether items carry ``depth``: ``DataConfig.depth_targets`` and the root records the sweeps."""
        return bool(self.config.depth_targets) and all(
            self.root.lidar(self.input_tokens(sid)[-1]) is not None for sid in self.sequence_ids[:1])

    def _depth(self, token: str, intrinsics: np.ndarray, ego_from_camera: np.ndarray) -> torch.Tensor:
        """The key frame's LIDAR_TOP points projected into its cameras: ``N x H x W`` metres."""
        lidar = self.root.lidar(token)
        if lidar is None:
            raise DataError(f"{self.root.root}: key frame {token} has no LIDAR_TOP sweep in the index")
        points = self._cached(("lidar", lidar["path"]), lambda: geo.transform_points(
            np.asarray(lidar["ego_from_lidar"], np.float64),
            read_lidar_points(safe_child(self.dataroot, lidar["path"], f"key frame {token}: LiDAR file"))))
        return torch.from_numpy(np.stack([
            depth_image(points, extrinsic, intrinsic, self.spec.image_size, self.config.min_depth)
            for intrinsic, extrinsic in zip(intrinsics, ego_from_camera)]))
