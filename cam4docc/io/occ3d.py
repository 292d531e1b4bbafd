"""Occ3D-nuScenes files: the dataset's own ``labels.npz``, our compact built frames and forecasts.

- ``read_labels`` / ``write_labels``: Occ3D's ``gts/<scene>/<sample token>/labels.npz``
  (``semantics``, ``mask_lidar``, ``mask_camera``: 200 x 200 x 16 uint8, ``cam4docc.occ3d``).
- ``write_frame`` / ``read_frame``: one key frame as the builder stores it
  (``ROOT/frames/<scene>/<sample token>.npz``): which voxels are not free as packed bits, their
  labels in flat order, both masks as packed bits, and the frame's boxes (global frame). A frame
  is written once, however many windows use it (up to 11).
- ``write_forecast`` / ``read_forecast``: a method's forecast of one window
  (``PRED/<sequence_id>.npz``): ``semantics`` Nf x 200 x 200 x 16 uint8, each step in its own
  future frame, stored the same packed way.
- ``move_to_frame``: a frame's semantics in another ego frame (nearest voxel under each target
  voxel's centre), for methods that want their inputs in the present frame.
Every reading error names the file (``Occ3DFormatError``).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path

import numpy as np

from cam4docc import geometry as geo
from cam4docc import occ3d
from cam4docc.errors import damaged_file_errors
from cam4docc.io.atomic import atomic_path, write_npz_deterministic
from cam4docc.io.npz import read_npz


class Occ3DFormatError(ValueError):
    """An Occ3D labels file, built frame or forecast is missing or malformed; the message names it."""


@dataclasses.dataclass
class Occ3DLabels:
    """One key frame: ``semantics`` X x Y x Z uint8 (0..17, 17 free), ``mask_lidar`` and
    ``mask_camera`` X x Y x Z bool (voxels the LiDAR / the cameras observe), in its ego frame."""

    semantics: np.ndarray
    mask_lidar: np.ndarray
    mask_camera: np.ndarray


@dataclasses.dataclass
class FrameBoxes:
    """A key frame's annotated boxes in the global frame: ``centres`` N x 3 m, ``sizes`` N x 3
    (w, l, h) m, ``rotations`` N x 4 quaternions (w, x, y, z), ``instances`` N instance tokens,
    ``categories`` N dataset category names."""

    centres: np.ndarray
    sizes: np.ndarray
    rotations: np.ndarray
    instances: np.ndarray
    categories: np.ndarray

    @classmethod
    def empty(cls) -> "FrameBoxes":
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0, "<U1"), np.zeros(0, "<U1"))

    @classmethod
    def from_records(cls, boxes) -> "FrameBoxes":
        """From ``sources.records.BoxRecord``s."""
        if not boxes:
            return cls.empty()
        return cls(np.stack([b.translation for b in boxes]).astype(np.float64),
                   np.stack([b.size for b in boxes]).astype(np.float64),
                   np.stack([b.rotation for b in boxes]).astype(np.float64),
                   np.asarray([b.instance_token for b in boxes], dtype=str),
                   np.asarray([b.category for b in boxes], dtype=str))


# --------------------------------------------------------------------------- Occ3D's labels.npz
def check_labels(path, semantics, mask_lidar, mask_camera) -> Occ3DLabels:
    """The three arrays as ``Occ3DLabels`` when they have Occ3D's shape and values; an
    Occ3DFormatError naming ``path`` otherwise."""
    arrays = {"semantics": semantics, "mask_lidar": mask_lidar, "mask_camera": mask_camera}
    for name, array in arrays.items():
        array = np.asarray(array)
        if array.shape != occ3d.SHAPE:
            raise Occ3DFormatError(f"{path}: {name} has shape {array.shape}, expected {occ3d.SHAPE}")
        if not (np.issubdtype(array.dtype, np.integer) or array.dtype == bool):
            raise Occ3DFormatError(f"{path}: {name} has dtype {array.dtype}, expected uint8")
        arrays[name] = array
    semantics = arrays["semantics"]
    if semantics.size and (semantics.min() < 0 or semantics.max() >= occ3d.NUM_LABELS):
        raise Occ3DFormatError(f"{path}: semantics holds {int(semantics.max())}, outside the labels 0..17")
    for name in ("mask_lidar", "mask_camera"):
        if arrays[name].size and (arrays[name].max() > 1 or arrays[name].min() < 0):
            raise Occ3DFormatError(f"{path}: {name} holds values other than 0 and 1")
    return Occ3DLabels(semantics.astype(np.uint8), arrays["mask_lidar"].astype(bool),
                       arrays["mask_camera"].astype(bool))


def read_labels(path: str | os.PathLike) -> Occ3DLabels:
    """An Occ3D ``labels.npz``; Occ3DFormatError naming the file when it is missing or malformed."""
    path = Path(path)
    if not path.is_file():
        raise Occ3DFormatError(f"{path}: Occ3D labels file not found")
    try:
        arrays = read_npz(path, limit=_label_limit)
    except damaged_file_errors() as error:
        raise Occ3DFormatError(f"{path}: cannot read Occ3D labels: {type(error).__name__}: {error}") from error
    missing = [name for name in occ3d.LABEL_MEMBERS if name not in arrays]
    if missing:
        raise Occ3DFormatError(f"{path}: no {', '.join(missing)} in the file (has {', '.join(sorted(arrays))})")
    return check_labels(path, *(arrays[name] for name in occ3d.LABEL_MEMBERS))


def _label_limit(name: str, arrays: dict) -> tuple[int, str]:
    return occ3d.GRID.num_voxels * 8, f"a {occ3d.SHAPE} array"


def write_labels(path: str | os.PathLike, labels: Occ3DLabels) -> None:
    """Write Occ3D's ``labels.npz`` (uint8 arrays, deflated, as the dataset ships it), atomically."""
    arrays = {"semantics": labels.semantics.astype(np.uint8), "mask_lidar": labels.mask_lidar.astype(np.uint8),
              "mask_camera": labels.mask_camera.astype(np.uint8)}
    with atomic_path(path) as tmp:
        write_npz_deterministic(tmp, arrays)


# --------------------------------------------------------------------------- packed volumes
def _pack(semantics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """X x Y x Z labels -> (packed bits of the voxels that are not free, their labels in flat order)."""
    flat = semantics.reshape(-1)
    occupied = flat != occ3d.FREE
    return np.packbits(occupied), flat[occupied].astype(np.uint8)


def _unpack(path, bits: np.ndarray, labels: np.ndarray) -> np.ndarray:
    occupied = np.unpackbits(np.asarray(bits, np.uint8), count=occ3d.GRID.num_voxels).astype(bool)
    if occupied.sum() != len(labels) or (len(labels) and labels.max() >= occ3d.FREE):
        raise Occ3DFormatError(f"{path}: {len(labels)} labels for {int(occupied.sum())} occupied voxels "
                               "(or a label that is not 0..16)")
    semantics = np.full(occ3d.GRID.num_voxels, occ3d.FREE, np.uint8)
    semantics[occupied] = labels
    return semantics.reshape(occ3d.SHAPE)


def _unpack_mask(path, bits: np.ndarray) -> np.ndarray:
    bits = np.asarray(bits, np.uint8)
    if len(bits) * 8 < occ3d.GRID.num_voxels:
        raise Occ3DFormatError(f"{path}: a packed mask of {len(bits)} bytes is short of {occ3d.SHAPE}")
    return np.unpackbits(bits, count=occ3d.GRID.num_voxels).astype(bool).reshape(occ3d.SHAPE)


def _read(path: Path, what: str) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise Occ3DFormatError(f"{path}: {what} not found")
    try:
        return read_npz(path, limit=_label_limit)
    except damaged_file_errors() as error:
        raise Occ3DFormatError(f"{path}: cannot read the {what}: {type(error).__name__}: {error}") from error


# --------------------------------------------------------------------------- built frames
def frame_path(root: str | os.PathLike, scene: str, sample_token: str) -> Path:
    from cam4docc.io.paths import safe_name

    return Path(root) / "frames" / safe_name(scene, "scene name") / f"{safe_name(sample_token, 'sample token')}.npz"


def write_frame(path: str | os.PathLike, labels: Occ3DLabels, boxes: FrameBoxes) -> int:
    """Write one built key frame atomically and byte-identically; returns its size in bytes."""
    bits, values = _pack(labels.semantics)
    arrays = {"occupied": bits, "labels": values, "mask_lidar": np.packbits(labels.mask_lidar.reshape(-1)),
              "mask_camera": np.packbits(labels.mask_camera.reshape(-1)),
              "box_centres": boxes.centres, "box_sizes": boxes.sizes, "box_rotations": boxes.rotations,
              "box_instances": np.asarray(boxes.instances, str), "box_categories": np.asarray(boxes.categories, str)}
    with atomic_path(path) as tmp:
        write_npz_deterministic(tmp, arrays)
    return Path(path).stat().st_size


def read_frame(path: str | os.PathLike, with_boxes: bool = False):
    """A built key frame: ``Occ3DLabels`` (and its ``FrameBoxes`` with ``with_boxes``)."""
    path = Path(path)
    arrays = _read(path, "built Occ3D frame (was the build interrupted? run it again)")
    try:
        labels = Occ3DLabels(_unpack(path, arrays["occupied"], arrays["labels"]),
                             _unpack_mask(path, arrays["mask_lidar"]), _unpack_mask(path, arrays["mask_camera"]))
        if not with_boxes:
            return labels
        boxes = FrameBoxes(*(np.asarray(arrays[f"box_{name}"]) for name in
                             ("centres", "sizes", "rotations", "instances", "categories")))
    except KeyError as error:
        raise Occ3DFormatError(f"{path}: no member {error} in a built Occ3D frame") from None
    if not (len(boxes.centres) == len(boxes.sizes) == len(boxes.rotations) == len(boxes.instances)):
        raise Occ3DFormatError(f"{path}: box arrays of different lengths")
    return labels, boxes


# --------------------------------------------------------------------------- forecasts
def write_forecast(path: str | os.PathLike, semantics: np.ndarray) -> int:
    """Write one window's forecast ``Nf x X x Y x Z`` (labels 0..17, each step in its own future
    ego frame) atomically; returns its size in bytes."""
    semantics = np.asarray(semantics)
    if semantics.ndim != 4 or semantics.shape[1:] != occ3d.SHAPE:
        raise ValueError(f"write_forecast {path}: semantics must be Nf x {occ3d.SHAPE}, got {semantics.shape}")
    if semantics.size and (semantics.min() < 0 or semantics.max() >= occ3d.NUM_LABELS):
        raise ValueError(f"write_forecast {path}: labels must be 0..17")
    packed = [_pack(step.astype(np.uint8)) for step in semantics]
    arrays = {"occupied": np.stack([bits for bits, _ in packed]),
              "label_offsets": np.cumsum([0] + [len(values) for _, values in packed]).astype(np.int64),
              "labels": np.concatenate([values for _, values in packed])}
    with atomic_path(path) as tmp:
        write_npz_deterministic(tmp, arrays)
    return Path(path).stat().st_size


def read_forecast(path: str | os.PathLike, num_future: int | None = None) -> np.ndarray:
    """A forecast written by ``write_forecast``: ``Nf x X x Y x Z`` uint8; Occ3DFormatError
    naming the file when it is missing, malformed or has another number of steps than ``num_future``."""
    path = Path(path)
    arrays = _read(path, "forecast")
    try:
        bits, offsets, labels = arrays["occupied"], np.asarray(arrays["label_offsets"]), arrays["labels"]
    except KeyError as error:
        raise Occ3DFormatError(f"{path}: no member {error} in an Occ3D forecast") from None
    if bits.ndim != 2 or offsets.shape != (len(bits) + 1,) or offsets[-1] != len(labels):
        raise Occ3DFormatError(f"{path}: {len(bits)} steps, {len(offsets)} offsets, {len(labels)} labels")
    if num_future is not None and len(bits) != num_future:
        raise Occ3DFormatError(f"{path}: {len(bits)} forecast steps, the protocol scores {num_future}")
    return np.stack([_unpack(path, bits[t], labels[offsets[t]:offsets[t + 1]]) for t in range(len(bits))])


def forecast_path(folder: str | os.PathLike, sequence_id: str) -> Path:
    from cam4docc.io.paths import safe_name

    return Path(folder) / f"{safe_name(sequence_id, 'sequence id')}.npz"


# --------------------------------------------------------------------------- frames
@functools.lru_cache(maxsize=2)
def _voxel_centres(grid: geo.VoxelGrid) -> np.ndarray:
    """Every voxel's centre in voxel units from the grid's lower corner, ``3 x N`` float64 in
    flat order (read-only; kept: each move needs them)."""
    centres = np.indices(grid.shape).reshape(3, -1) + 0.5
    centres.flags.writeable = False
    return centres


def move_to_frame(semantics: np.ndarray, target_from_source: np.ndarray, grid: geo.VoxelGrid = occ3d.GRID,
                  fill: int = occ3d.FREE) -> np.ndarray:
    """``semantics`` X x Y x Z of a source ego frame seen in a target ego frame (4 x 4
    ``target_from_source``, metres): every target voxel takes the label of the source voxel
    under its centre (inverse mapping, so a rotated surface stays closed), ``fill`` outside."""
    source_from_target = geo.invert_transform(target_from_source)
    lower, size = np.asarray(grid.lower), grid.voxel_size
    # voxel units: p_source = R (lower + size u) + t  ->  u_source = R u + (R lower + t - lower) / size
    offset = (source_from_target[:3, :3] @ lower + source_from_target[:3, 3] - lower) / size
    coordinates = source_from_target[:3, :3] @ _voxel_centres(grid)
    coordinates += offset[:, None]
    index = np.floor(coordinates).astype(np.int32)
    shape = grid.shape
    inside = ((index[0] >= 0) & (index[0] < shape[0]) & (index[1] >= 0) & (index[1] < shape[1])
              & (index[2] >= 0) & (index[2] < shape[2]))
    flat = (index[0][inside] * shape[1] + index[1][inside]) * shape[2] + index[2][inside]
    out = np.full(grid.num_voxels, fill, np.uint8)
    out[inside] = semantics.reshape(-1)[flat]
    return out.reshape(shape)
