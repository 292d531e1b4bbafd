"""Training targets at the model's resolution: block labels, block-mean flow, LiDAR depth.

Block downsampling (``voxel_factor`` = f): each model voxel covers an f x f x f block of built
voxels. Count the block's voxels per class (free, GMO, GSO; with eight GMO classes free, the
categories 1..8, GSO 9) and the ignored ones; then one of two rules (``DataConfig.block_rule``)
labels the block:

- ``occupied`` (default; OpenOccupancy's rule, which the public reference implementation
  trains with): a block holding any non-free voxel takes its most frequent non-free value
  (GMO, GSO or IGNORE; ties go to the smaller class id: GMO, then GSO), except that a block whose most frequent
  non-free value has a single voxel beside free ones is IGNORE (one voxel in f^3 says little);
  an all-free block is free. Thin surfaces (road, walls: GSO) and small objects survive
  coarse grids.
- ``majority``: the most frequent class when its lead over the runner-up is larger than the
  number of ignored voxels; otherwise *ambiguous* -> IGNORE. The best labels for IoU at a
  coarse grid, but a surface thinner than half a block vanishes (at f = 8, 1.6 m voxels, the
  ground plane and most pedestrians are lost) and GMO becomes rarer.

Flow at model resolution: the mean of the 3D backward centripetal flow of the block's GMO
voxels, divided by the model voxel size (model-voxel units); ``flow_mask`` is true where the
block's label is GMO (one of the eight categories with eight classes; so blocks with a few GMO
voxels but another label carry no flow loss).
"""

from __future__ import annotations

import numpy as np

from cam4docc.data.config import DataError
from cam4docc.geometry import VoxelGrid, invert_transform, project_to_image, transform_points
from cam4docc.io.labels import FREE, GMO, GSO, IGNORE
from cam4docc.io.sparse import SparseFrames
from cam4docc.sources.records import LIDAR_POINT_BYTES, LIDAR_POINT_FLOATS

#: The scored classes of one-class labels, in count-column order (after free, before ignore).
_CLASSES = (GMO, GSO)


def _codes(classes: tuple[int, ...]) -> tuple[int, ...]:
    """Class codes used for counting: position in this tuple = count column (free, ``classes``, ignore)."""
    return (FREE, *classes, IGNORE)


def block_index(grid: VoxelGrid, flat: np.ndarray, factor: int) -> np.ndarray:
    """Flat indices ``M`` of ``grid`` -> flat indices ``M`` of their block in ``grid.coarsen(factor)``."""
    coarse = grid.coarsen(factor)
    return coarse.flatten(grid.unflatten(flat) // factor)


def block_counts(grid: VoxelGrid, flat: np.ndarray, label: np.ndarray, factor: int,
                 classes: tuple[int, ...] = _CLASSES) -> np.ndarray:
    """Per-block class counts ``X' * Y' * Z' x C`` (int64; columns free, ``classes`` (GMO, GSO, or
    the eight categories and GSO), ignore: C = len(classes) + 2) of one frame given by its non-free
    voxels (flat indices ``M`` and labels ``M``)."""
    coarse = grid.coarsen(factor)
    codes = _codes(classes)
    code = np.full(len(label), -1, np.int64)
    for column, value in enumerate(codes):
        code[label == value] = column
    if np.any(code < 0):
        bad = sorted(set(np.unique(label).tolist()) - set(codes))
        raise ValueError(f"labels contain unknown class ids {bad} (expected {codes})")
    columns = len(codes)
    counts = np.bincount(block_index(grid, flat, factor) * columns + code, minlength=coarse.num_voxels * columns)
    counts = counts.reshape(coarse.num_voxels, columns)
    counts[:, 0] += factor**3 - counts.sum(axis=1)  # unlisted voxels are free
    return counts


#: The rules of block downsampling (module docstring).
BLOCK_RULES = ("occupied", "majority")


def occupied_from_counts(counts: np.ndarray, classes: tuple[int, ...] = _CLASSES) -> np.ndarray:
    """Block labels ``B`` (uint8) from counts ``B x C`` (free, ``classes``, ignore: ``block_counts``)
    by the ``occupied`` rule in the module docstring."""
    non_free = counts[:, 1:]
    best = np.argmax(non_free, axis=1)  # first maximum: GMO before GSO before ignore
    count = non_free[np.arange(len(counts)), best]
    label = np.asarray(_codes(classes)[1:], np.uint8)[best]
    label = np.where(count == 0, np.uint8(FREE), label)
    return np.where((count == 1) & (counts[:, 0] > 0), np.uint8(IGNORE), label).astype(np.uint8)


def mode_from_counts(counts: np.ndarray, classes: tuple[int, ...] = _CLASSES) -> np.ndarray:
    """Block labels ``B`` (uint8) from counts ``B x C`` (free, ``classes``, ignore: ``block_counts``)
    by the ``majority`` rule in the module docstring."""
    scored = counts[:, :-1]
    order = np.argsort(-scored, axis=1, kind="stable")
    best = np.take_along_axis(scored, order[:, :1], axis=1)[:, 0]
    second = np.take_along_axis(scored, order[:, 1:2], axis=1)[:, 0]
    label = np.asarray(_codes(classes)[:-1], np.uint8)[order[:, 0]]
    return np.where(best - second > counts[:, -1], label, np.uint8(IGNORE)).astype(np.uint8)


def downsample_labels(labels: SparseFrames, grid: VoxelGrid, factor: int, rule: str = "occupied",
                      classes: tuple[int, ...] = _CLASSES) -> np.ndarray:
    """Sparse labels (payload ``label``) -> dense uint8 ``T x X' x Y' x Z'`` at ``factor``
    times coarser voxels, by ``rule`` (``BLOCK_RULES``, module docstring). ``classes``: the
    label ids besides free and ignore (``(GMO, GSO)``, or ``Task.classes`` of eight-class labels)."""
    rules = {"occupied": occupied_from_counts, "majority": mode_from_counts}
    if rule not in rules:
        raise ValueError(f"block rule must be one of {BLOCK_RULES}, got {rule!r}")
    coarse = grid.coarsen(factor)
    frames = []
    for t in range(labels.num_frames):
        flat, values = labels.frame(t)
        frames.append(rules[rule](block_counts(grid, flat, values["label"], factor, classes), classes))
    if not frames:
        return np.zeros((0,) + coarse.shape, np.uint8)
    return np.stack(frames).reshape((len(frames),) + coarse.shape)


def downsample_flow(
    flow: list[tuple[np.ndarray, np.ndarray]], grid: VoxelGrid, factor: int
) -> np.ndarray:
    """Per-frame GMO flows (flat indices ``M``, ``M x 3`` metres) -> float32
    ``T x 3 x X' x Y' x Z'``: the block mean, in model-voxel units (metres / coarse voxel size);
    zero in blocks without GMO voxels."""
    coarse = grid.coarsen(factor)
    result = np.zeros((len(flow), 3, coarse.num_voxels), np.float32)
    for t, (flat, vectors) in enumerate(flow):
        if len(flat) == 0:
            continue
        block = block_index(grid, flat, factor)
        count = np.bincount(block, minlength=coarse.num_voxels)
        occupied = count > 0
        for axis in range(3):
            total = np.bincount(block, weights=vectors[:, axis], minlength=coarse.num_voxels)
            result[t, axis, occupied] = total[occupied] / count[occupied] / coarse.voxel_size
    return result.reshape((len(flow), 3) + coarse.shape)


def depth_image(
    points_lidar: np.ndarray,
    lidar_from_camera: np.ndarray,
    intrinsic: np.ndarray,
    size: tuple[int, int],
    min_depth: float,
) -> np.ndarray:
    """LiDAR points ``P x 3`` (metres, LIDAR_TOP frame) -> depth image float32 ``H x W``
    (metres along the camera's z axis, 0 where no point falls; the nearest point wins).

    ``intrinsic`` is the 3 x 3 of the image *as the model sees it* (after resize/crop); pixel
    (row v, column u) holds points whose projection rounds to it (pixel centres at integers)."""
    height, width = size
    depth_map = np.zeros((height, width), np.float32)
    points_camera = transform_points(invert_transform(lidar_from_camera), np.asarray(points_lidar, np.float64))
    pixels, depth = project_to_image(points_camera, intrinsic)
    keep = np.isfinite(depth) & (depth >= min_depth)
    pixels, depth = pixels[keep], depth[keep]
    column = np.floor(pixels[:, 0] + 0.5).astype(np.int64)
    row = np.floor(pixels[:, 1] + 0.5).astype(np.int64)
    inside = (column >= 0) & (column < width) & (row >= 0) & (row < height)
    column, row, depth = column[inside], row[inside], depth[inside]
    if len(depth) == 0:
        return depth_map
    pixel = row * width + column
    order = np.lexsort((depth, pixel))  # by pixel, then nearest first
    first = np.ones(len(order), bool)
    first[1:] = pixel[order][1:] != pixel[order][:-1]
    chosen = order[first]
    depth_map.reshape(-1)[pixel[chosen]] = depth[chosen]
    return depth_map


def read_lidar_points(path) -> np.ndarray:
    """A nuScenes ``.pcd.bin`` (float32 x 5: x y z intensity ring) -> points ``P x 3`` metres.
    DataError naming the file when it is missing, its size is not a whole number of points, or
    a point is not finite."""
    from pathlib import Path

    path = Path(path)
    try:
        raw = np.fromfile(path, dtype=np.float32)
    except FileNotFoundError:
        raise DataError(f"{path}: LIDAR_TOP point cloud not found (is data.dataroot right?)") from None
    size = path.stat().st_size  # (np.fromfile drops a tail shorter than one float without a word)
    if size % LIDAR_POINT_BYTES:
        raise DataError(f"{path}: {size} bytes is not a whole number of {LIDAR_POINT_BYTES}-byte LiDAR points "
                        f"({LIDAR_POINT_FLOATS} float32: x y z intensity ring)")
    points = raw.reshape(-1, LIDAR_POINT_FLOATS)[:, :3]
    bad = int(np.sum(~np.isfinite(points).all(axis=1)))
    if bad:  # NaN points would project nowhere and leave a silent, empty depth target
        raise DataError(f"{path}: {bad} of {len(points)} LiDAR points are not finite")
    return points
