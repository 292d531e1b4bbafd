"""Fine-grained (nuScenes-Occupancy) labels: stored once per key frame, moved into a sequence's
present frame when read.

A key frame's occupied voxels are written once, in that frame's own LiDAR grid
(``ROOT/<split>/frames/<scene>_<index>.npz``), however many sequences use it (up to Nf + 1);
a sequence stores only which frames it uses, the transform of each into its present frame,
and the instance id of each movable-class voxel (``FineLinks``). ``resample_to_present``
moves a frame by inverse mapping: every present-frame voxel takes the class of the source
voxel under its centre, so a rotated surface stays closed (moving voxel centres forward and
re-binning them leaves empty cells between them).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path

import numpy as np

from cam4docc.errors import damaged_file_errors
from cam4docc.geometry import VoxelGrid
from cam4docc.io.atomic import atomic_path, write_npz_deterministic
from cam4docc.io.npz import read_npz
from cam4docc.io.paths import safe_name
from cam4docc.io.sparse import delta_decode, varint_decode, varint_encode
from cam4docc.tasks import FREE, IGNORE

#: Folder of the shared key-frame files inside a split.
FRAMES_DIR = "frames"

# nuScenes-Occupancy (OpenOccupancy) class ids.
OCC_NOISE = 0
OCC_MOVABLE = (2, 3, 4, 5, 6, 7, 9, 10)  # bicycle bus car construction motorcycle pedestrian trailer truck
OCC_STATIC = (1, 8, 11, 12, 13, 14, 15, 16)  # barrier cone driveable other-flat sidewalk terrain manmade vegetation
MOVABLE = np.isin(np.arange(256), OCC_MOVABLE)  # class id -> movable?
#: Grids the move handles (its index arithmetic is int32; Cam4DOcc's has 10.5 M voxels).
MAX_VOXELS = 1 << 30
STATIC = np.isin(np.arange(256), OCC_STATIC)  # class id -> static?


class FineFormatError(ValueError):
    """A key-frame file is missing or malformed; the message names it."""


@dataclasses.dataclass
class FineFrame:
    """The occupied voxels of one key frame in its own LiDAR grid: ``flat`` N sorted, unique
    flat indices of ``grid`` (int64, or int32 as ``read_frame`` gives them), ``cls`` N uint8
    OpenOccupancy classes (255 = noise)."""

    grid: VoxelGrid
    flat: np.ndarray
    cls: np.ndarray


@dataclasses.dataclass
class FineLinks:
    """How a sequence's fine labels derive from key frames, for t = 0..Nf.

    ``frames``: the key-frame file names (no suffix); ``present_from_frame``: float64
    (Nf + 1) x 4 x 4, each frame's LiDAR frame -> the present one (metres); ``instances``: per
    frame, uint16 the instance id (0 = none) of each of its movable-class voxels, in the frame's
    voxel order (the other voxels have none)."""

    frames: list[str]
    present_from_frame: np.ndarray
    instances: list[np.ndarray]

    def encode(self) -> dict[str, np.ndarray]:
        return {"fine/frames": np.asarray(self.frames, dtype=str),
                "fine/present_from_frame": np.asarray(self.present_from_frame, np.float64),
                "fine/instance_offsets": np.cumsum([0] + [len(ids) for ids in self.instances]).astype(np.int64),
                "fine/instance": np.concatenate(self.instances).astype(np.uint16) if self.instances else
                np.zeros(0, np.uint16)}

    @classmethod
    def decode(cls, arrays) -> "FineLinks":
        """From ``encode``'s arrays; ValueError or KeyError when they do not fit together."""
        frames = [str(name) for name in arrays["fine/frames"]]
        transforms, offsets = np.asarray(arrays["fine/present_from_frame"]), np.asarray(arrays["fine/instance_offsets"])
        ids = np.asarray(arrays["fine/instance"])
        if transforms.shape != (len(frames), 4, 4) or offsets.shape != (len(frames) + 1,) or offsets[-1] != len(ids):
            raise ValueError(f"{len(frames)} frames, transforms {transforms.shape}, instance offsets {offsets.shape}")
        return cls(frames, transforms, [ids[lo:hi] for lo, hi in zip(offsets[:-1], offsets[1:])])

    def present_labels(self, t: int, grid: VoxelGrid, source: FineFrame, label_of_class: np.ndarray,
                       out: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Frame t's task labels in the present ``grid``, for scoring: flat indices M (int32, or
        the key frame's own when it is the present frame and ``out`` is None) in no particular
        order and payload ``label`` (uint8 M): ``label_of_class`` (uint8 256: OpenOccupancy class
        -> task label) of each voxel's class, IGNORE for a movable class of no instance; voxels
        labelled FREE are left out. The same voxels and labels as ``present_frame`` (and the
        sort, instance ids and payload copies it makes are skipped). ``out``: (int32, uint8)
        arrays with room for 8 per key-frame voxel, written and returned as views."""
        from cam4docc.io import kernels  # (numba, imported when first needed)

        label = np.empty(len(source.cls), np.uint8)
        movable = kernels.task_labels(source.cls, label_of_class, MOVABLE, np.asarray(self.instances[t], np.uint16),
                                      IGNORE, label)
        if movable != len(self.instances[t]):
            raise ValueError(f"frame {self.frames[t]}: {movable} movable-class voxels, "
                             f"{len(self.instances[t])} instance ids")
        moved = _moved(grid, source.grid, source.flat, self.present_from_frame[t], label, FREE, out)
        if moved is None:  # the present frame itself
            keep = label != FREE
            flat, label = (source.flat, label) if keep.all() else (source.flat[keep], label[keep])
            if out is None:
                return flat, {"label": label}
            out[0][:len(flat)], out[1][:len(flat)] = flat, label
            moved = out[0][:len(flat)], out[1][:len(flat)]
        elif out is None:
            moved = moved[0].copy(), moved[1].copy()  # (out of this thread's workspace)
        return moved[0], {"label": moved[1]}

    def present_frame(self, t: int, grid: VoxelGrid, source: FineFrame) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Frame t in the present ``grid``: sorted flat indices M and payloads ``cls`` (uint8; a
        movable-class voxel of no instance becomes 255) and ``instance`` (uint16, 0 = none)."""
        flat, position = resample_to_present(grid, source.grid, source.flat, self.present_from_frame[t])
        from cam4docc.io import kernels  # (numba, imported when first needed)

        cls, instance = np.empty(len(flat), np.uint8), np.empty(len(flat), np.uint16)
        movable = kernels.fine_payloads(source.cls, MOVABLE, np.asarray(self.instances[t], np.uint16), position,
                                        IGNORE, cls, instance, kernels.workspace("instance_of", len(source.cls),
                                                                                 np.uint16))
        if movable != len(self.instances[t]):
            raise ValueError(f"frame {self.frames[t]}: {movable} movable-class voxels, "
                             f"{len(self.instances[t])} instance ids")
        return flat, {"cls": cls, "instance": instance}


def frame_path(root: str | os.PathLike, split: str, name: str) -> Path:
    return Path(root) / safe_name(split, "split") / FRAMES_DIR / f"{safe_name(name, 'key frame name')}.npz"


def write_frame(path: str | os.PathLike, frame: FineFrame) -> int:
    """Write one key frame atomically and byte-identically; returns its size in bytes."""
    grid = np.asarray([*frame.grid.lower, *frame.grid.upper, frame.grid.voxel_size], np.float64)
    flat = np.asarray(frame.flat, np.int64)
    first = flat[:1].copy()
    delta = np.diff(flat, prepend=first)  # 0, then the gaps: small, stored as varints (io.sparse)
    if len(delta) > 1 and delta[1:].min() <= 0:
        raise ValueError("write_frame: flat indices must be sorted and unique")
    arrays = {"grid": grid, "first": first, "gaps": varint_encode(delta),
              "cls": np.asarray(frame.cls, np.uint8)}
    with atomic_path(path) as tmp:
        write_npz_deterministic(tmp, arrays)
    return Path(path).stat().st_size


def read_frame(path: str | os.PathLike) -> FineFrame:
    """A key frame written by ``write_frame`` (its arrays read-only, ``flat`` int32 on grids
    below ``MAX_VOXELS``); FineFormatError naming the file otherwise. The last few frames read
    are kept: consecutive sequences share Nf of their Nf + 1 key frames."""
    try:
        status = os.stat(path)
    except FileNotFoundError as error:
        raise FineFormatError(f"{path}: key-frame file not found (was the build interrupted? run it again)") from error
    return _read_frame(str(path), status.st_mtime_ns, status.st_size)


def clear_frame_cache() -> None:
    """Forget the key frames ``read_frame`` keeps (to time or test a read from the files)."""
    _read_frame.cache_clear()


@functools.lru_cache(maxsize=12)
def _read_frame(path: str, mtime_ns: int, size: int) -> FineFrame:
    """``read_frame`` of one version of a file (its modification time and size)."""
    try:
        arrays = read_npz(path, writable=False, limit=_member_limit, first=("grid", "cls"))  # (read-only: cached)
        grid, first, cls = arrays["grid"], arrays["first"], arrays["cls"]
        voxel_grid = VoxelGrid(tuple(grid[:3]), tuple(grid[3:6]), float(grid[6]))
        dtype = np.int32 if voxel_grid.num_voxels < MAX_VOXELS else np.int64  # (what the move reads)
        first = first[:1] if len(first) else None
        if "gaps" in arrays:
            flat = varint_decode(arrays["gaps"], np.asarray([0, len(cls)], np.int64), first, dtype)
        else:  # (a frame written before the varints)
            flat = delta_decode(arrays["delta"], np.asarray([0, len(arrays["delta"])], np.int64), first, dtype)
        frame = FineFrame(voxel_grid, flat, cls)
    except damaged_file_errors() as error:
        raise FineFormatError(f"{path}: cannot read key-frame labels: {type(error).__name__}: {error}") from error
    if len(frame.cls) != len(frame.flat) or (len(frame.flat) and frame.flat[-1] >= frame.grid.num_voxels):
        raise FineFormatError(f"{path}: {len(frame.cls)} classes for {len(frame.flat)} voxels of {frame.grid.shape}")
    frame.flat.flags.writeable = frame.cls.flags.writeable = False
    return frame


def _member_limit(name: str, arrays: dict[str, np.ndarray]) -> tuple[int, str]:
    """The most bytes of a key-frame file's member ``name`` (``io.npz.Limit``): its own grid
    (read first; below ``MAX_VOXELS``, as the move needs) bounds the voxels' classes, which
    (read next) bound the gaps. ValueError for a grid that is not one."""
    if name == "grid":
        return 7 * 8, "a float64 grid (lower, upper, voxel size)"
    if name == "first":
        return 8, "one first flat index"
    if name in ("gaps", "delta") and "cls" in arrays:  # (the classes were bounded by the grid)
        return {"gaps": 5, "delta": 8}[name] * len(arrays["cls"]), f"the gaps of {len(arrays['cls'])} voxels"
    grid = arrays.get("grid")
    if grid is None or grid.shape != (7,) or grid.dtype.kind != "f":
        raise ValueError(f"{name}: no float64 (7,) array 'grid' (lower, upper, voxel size) to bound it")
    voxels = VoxelGrid(tuple(grid[:3]), tuple(grid[3:6]), float(grid[6])).num_voxels
    if voxels >= MAX_VOXELS:
        raise ValueError(f"grid: {voxels} voxels, grids of 2**30 voxels or more are not supported")
    if name == "cls":
        return voxels, f"the uint8 classes of {voxels} voxels"
    return 0, "nothing (not a key-frame member, or gaps without classes)"


# --------------------------------------------------------------------------- inverse mapping
#: Slack (voxels) on a moved source cube's extent: the candidates are found in float32.
_SLACK = 1e-3


def resample_to_present(grid: VoxelGrid, source: VoxelGrid, flat: np.ndarray,
                        present_from_source: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour inverse mapping of a sparse frame into the present grid.

    ``flat`` N sorted flat indices of occupied voxels of ``source``; ``present_from_source``
    4 x 4 (metres). A voxel of ``grid`` is occupied when the point of ``source`` under its
    centre lies in an occupied voxel: returns its sorted flat indices M (int64) and, for each,
    the position (M, int64) of that source voxel in ``flat``. Each present voxel has one source
    voxel, so no vote is needed (source voxels may be smaller than the grid's, not larger). Only
    the present voxels near a source voxel's image are tested (the 1-2 per axis that the moved
    cube can cover), so the cost grows with N, not the grid. The arithmetic is float32: a
    present voxel's source is computed from its own index alone, so it is claimed once."""
    moved = _moved(grid, source, flat, present_from_source, np.arange(len(flat), dtype=np.int32), -1)
    if moved is None:
        return np.asarray(flat, np.int64), np.arange(len(flat), dtype=np.int64)
    from cam4docc.io import kernels  # (numba, imported when first needed)

    return kernels.sort_moved(*moved, int(grid.num_voxels - 1).bit_length())


def _moved(grid: VoxelGrid, source: VoxelGrid, flat: np.ndarray, present_from_source: np.ndarray,
           payload: np.ndarray, drop: int, out=None) -> tuple[np.ndarray, np.ndarray] | None:
    """``resample_to_present``'s pairs in no order: (present flat int32 M, the ``payload`` (N) of
    each one's source voxel), leaving out source voxels whose payload is ``drop`` (views of
    ``out`` or of this thread's workspace: ``kernels.moved_voxels``), or None when ``source`` is
    ``grid`` and the transform the identity (every voxel stays)."""
    transform = np.asarray(present_from_source, np.float64)
    if source.voxel_size > grid.voxel_size + 1e-9:
        raise ValueError(f"resample_to_present: source voxels ({source.voxel_size} m) larger than the grid's "
                         f"({grid.voxel_size} m) are not supported")
    if max(grid.num_voxels, source.num_voxels) >= MAX_VOXELS:
        raise ValueError("resample_to_present: grids of 2**30 voxels or more are not supported")
    if source == grid and np.array_equal(transform, np.eye(4)):
        return None
    scale = source.voxel_size / grid.voxel_size
    # present continuous index u (voxel p spans [p, p + 1)) = A s + b for source integer index s
    a = transform[:3, :3] * scale
    b = (transform[:3, :3] @ (np.asarray(source.lower) + 0.5 * source.voxel_size) + transform[:3, 3]
         - np.asarray(grid.lower)) / grid.voxel_size
    a_inv = _inverse3(a)
    b_inv = a_inv @ (0.5 - b) + 0.5  # source index of present voxel p = floor(a_inv p + b_inv)
    half = 0.5 * np.abs(a).sum(axis=1) + _SLACK  # half extent of a moved source cube along each axis
    # present candidates: centres p + 0.5 within the cube's extent, from ceil(a s + b - 0.5 - half)
    forward = np.column_stack([a, b - 0.5 - half]).astype(np.float32, order="C")  # (C order: one compiled variant)
    threshold = (1 - 2 * half).astype(np.float32)  # a second candidate when a s + b - 0.5 - half >= first + this
    inverse = np.column_stack([a_inv, b_inv]).astype(np.float32, order="C")
    from cam4docc.io import kernels  # (numba, imported when first needed)

    return kernels.moved_voxels(np.asarray(flat, np.int32), np.asarray(source.shape, np.int64),
                                np.asarray(grid.shape, np.int64), forward, threshold, inverse, payload, drop, out)


def _inverse3(matrix: np.ndarray) -> np.ndarray:
    """Inverse of a 3 x 3 matrix by its cofactors (``np.linalg.inv`` wakes LAPACK's threads:
    milliseconds of CPU on a busy machine); ValueError when it is singular."""
    r0, r1, r2 = matrix
    columns = [_cross(r1, r2), _cross(r2, r0), _cross(r0, r1)]
    cofactors = np.asarray(columns, np.float64).T
    determinant = float(r0 @ cofactors[:, 0])
    if abs(determinant) < 1e-12:
        raise ValueError("resample_to_present: the transform's rotation is singular")
    return cofactors / determinant


def _cross(a: np.ndarray, b: np.ndarray) -> list[float]:
    """``np.cross`` of two 3-vectors, the same float64 operations in plain floats (np.cross costs
    ~30 us of Python)."""
    a0, a1, a2 = (float(v) for v in a)
    b0, b1, b2 = (float(v) for v in b)
    return [a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0]
