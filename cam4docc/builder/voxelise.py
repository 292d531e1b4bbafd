"""Voxel labels of one sequence: inflated GMO from boxes, instance centres, and fine-grained
nuScenes-Occupancy voxels with the valid instance of each movable-class voxel (found in the
voxels' own frame; ``cam4docc.io.fine`` moves them into the present frame when read).

Every function works on sparse flat indices (``cam4docc.geometry.VoxelGrid`` order); no dense
10 M-voxel array is made. Boxes are voxelised one at a time by ``VoxelGrid.voxels_in_box``,
whose cost grows with the box, not the grid.
"""

from __future__ import annotations

import numpy as np

from cam4docc import geometry
from cam4docc.builder.tracks import WindowInstance
from cam4docc.io.labels import IGNORE, OCC_MOVABLE, OCC_STATIC
from cam4docc.io.sparse import SparseFrames

#: Priority of fine classes when a voxel is listed twice with tied votes: movable > static >
#: ignore (thin moving objects would otherwise vanish under the ground they stand on).
FINE_PRIORITY = np.zeros(256, dtype=np.int64)
FINE_PRIORITY[list(OCC_STATIC)] = 1
FINE_PRIORITY[list(OCC_MOVABLE)] = 2
_VALID_FINE = np.zeros(256, dtype=bool)
_VALID_FINE[list(OCC_STATIC) + list(OCC_MOVABLE) + [0, IGNORE]] = True


class OccupancyError(ValueError):
    """A nuScenes-Occupancy file is missing or malformed; the message names the file."""


# --------------------------------------------------------------------------- inflated GMO
def voxelise_boxes(
    grid: geometry.VoxelGrid, boxes: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]], mode: str = "oriented"
) -> tuple[np.ndarray, np.ndarray]:
    """Voxels covered by boxes ``(id, centre (3,) m, size (w, l, h) m, rotation 3 x 3)``.

    Returns sorted unique flat indices M (int64) and their ids M (uint16). A voxel covered by
    several boxes goes to the box whose centre is nearest to the voxel centre (ties: lower id)."""
    if not boxes:
        return np.zeros(0, np.int64), np.zeros(0, np.uint16)
    ident = np.array([b[0] for b in boxes], np.int64)
    centres = np.stack([b[1] for b in boxes])
    flat, which = grid.voxels_in_boxes(centres, np.stack([b[2] for b in boxes]), np.stack([b[3] for b in boxes]), mode)
    ids = ident[which]
    order = np.argsort(flat, kind="stable")
    flat, ids, which = flat[order], ids[order], which[order]
    repeated = flat[1:] == flat[:-1]
    if repeated.any():
        shared = np.zeros(len(flat), bool)
        shared[1:] |= repeated
        shared[:-1] |= repeated
        distance = np.zeros(len(flat))
        where = np.flatnonzero(shared)
        distance[where] = np.linalg.norm(grid.flat_to_centre(flat[where]) - centres[which[where]], axis=1)
        order = np.lexsort((ids, distance, flat))
        flat, ids = flat[order], ids[order]
        first = np.concatenate([[True], flat[1:] != flat[:-1]])
        flat, ids = flat[first], ids[first]
    return flat, ids.astype(np.uint16)


def gmo_labels(
    grid: geometry.VoxelGrid,
    instances: list[WindowInstance],
    num_past: int,
    num_future: int,
    box_mode: str = "oriented",
    flow_centre: str = "box",
) -> tuple[SparseFrames, np.ndarray]:
    """Inflated GMO labels of frames t = 0..Nf and instance centres of t = -Np..Nf.

    Returns ``SparseFrames`` (Nf + 1 frames, payload ``instance`` uint16) and ``centres``
    float32 (Np + Nf + 1) x (K + 1) x 3 in metres, NaN where an instance has no box (row 0
    unused). ``flow_centre="box"``: the box centre (also where the box is outside the grid);
    ``"voxel_mean"``: the mean centre of the voxels inside its box (NaN if none)."""
    if flow_centre not in ("box", "voxel_mean"):
        raise ValueError(f"flow_centre must be 'box' or 'voxel_mean', got {flow_centre!r}")
    centres = np.full((num_past + num_future + 1, len(instances) + 1, 3), np.nan, np.float32)
    frames = []
    for t in range(-num_past, num_future + 1):
        present = [(i.id, i.boxes[t]) for i in instances if t in i.boxes]
        if flow_centre == "box":
            for ident, box in present:
                centres[t + num_past, ident] = box.centre
        elif present:
            flat, which = grid.voxels_in_boxes(
                np.stack([b.centre for _, b in present]), np.stack([b.size for _, b in present]),
                np.stack([b.rotation for _, b in present]), box_mode,
            )
            sums = np.zeros((len(present), 3))
            np.add.at(sums, which, grid.flat_to_centre(flat))
            counts = np.bincount(which, minlength=len(present))
            ids = np.array([ident for ident, _ in present])
            centres[t + num_past, ids[counts > 0]] = sums[counts > 0] / counts[counts > 0, None]
        if t >= 0:
            labelled = [i for i in instances if t in i.labelled]
            boxes = [(i.id, i.boxes[t].centre, i.boxes[t].size, i.boxes[t].rotation) for i in labelled]
            flat, ids = voxelise_boxes(grid, boxes, box_mode)
            frames.append((flat, {"instance": ids}))
    return SparseFrames.concatenate(grid.shape, frames), centres


# --------------------------------------------------------------------------- fine labels
def load_occupancy(path, occupancy_grid: geometry.VoxelGrid) -> tuple[np.ndarray, np.ndarray]:
    """Read one nuScenes-Occupancy file: rows [z, y, x, cls] (or [z, y, x, vx, vy, vz, cls]) of
    voxel indices in ``occupancy_grid`` (that frame's LiDAR frame).

    Returns sorted unique flat indices N (int64) of ``occupancy_grid`` and classes N uint8, with
    noise (class 0) mapped to ``IGNORE`` and a voxel listed twice resolved by ``pool_voxels``.
    Raises OccupancyError naming the file."""
    try:
        array = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise OccupancyError(f"occupancy file {path}: not found") from None
    except (OSError, ValueError) as error:
        raise OccupancyError(f"occupancy file {path}: cannot read: {error}") from error
    if array.dtype.kind not in "iuf":  # np.isfinite on strings or objects is a TypeError
        raise OccupancyError(f"occupancy file {path}: expected numbers, got dtype {array.dtype}")
    if array.ndim != 2 or array.shape[1] not in (4, 7):
        raise OccupancyError(f"occupancy file {path}: expected N x 4 or N x 7 rows, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise OccupancyError(f"occupancy file {path}: non-finite values")
    zyx = array[:, :3].astype(np.int64)
    cls = array[:, -1].astype(np.int64)
    index = zyx[:, ::-1]
    if len(index) and not _in_grid(index, occupancy_grid.shape).all():
        raise OccupancyError(f"occupancy file {path}: voxel indices outside the {occupancy_grid.shape} grid")
    if len(cls) and (cls.min() < 0 or cls.max() > 255 or not _VALID_FINE[cls].all()):
        raise OccupancyError(f"occupancy file {path}: class ids outside 0..16 (and 255)")
    cls = cls.astype(np.uint8)
    cls[cls == 0] = IGNORE
    return pool_voxels(occupancy_grid.flatten(index), cls)


def _in_grid(index: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """``VoxelGrid.in_range`` for N x 3 int64 indices, one column at a time (3x faster than
    reducing over the last axis); negative values wrap to huge unsigned ones."""
    unsigned = index.view(np.uint64) if index.dtype == np.int64 else index.astype(np.int64).view(np.uint64)
    return (unsigned[:, 0] < shape[0]) & (unsigned[:, 1] < shape[1]) & (unsigned[:, 2] < shape[2])


def pool_voxels(flat: np.ndarray, cls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices N (any order, repeats allowed) and classes N uint8 -> sorted unique flat
    indices M and one class each: the most frequent class of a voxel, ties to ``FINE_PRIORITY``."""
    key, counts = np.unique(np.asarray(flat, np.int64) * 256 + cls, return_counts=True)
    flat, cls = key >> 8, (key & 255).astype(np.uint8)
    if len(flat) and np.any(flat[1:] == flat[:-1]):
        order = np.lexsort((FINE_PRIORITY[cls], counts, flat))
        flat, cls = flat[order], cls[order]
        last = np.concatenate([flat[1:] != flat[:-1], [True]])
        flat, cls = flat[last], cls[last]
    return flat, cls


def assign_fine_instances(
    grid: geometry.VoxelGrid, flat: np.ndarray, cls: np.ndarray, boxes: list[tuple], margin: float
) -> np.ndarray:
    """The valid instance of each movable-class fine voxel: the box (grown by ``margin`` metres on
    every side) that contains its centre, the nearest box centre when several do; 0 for every
    other voxel (a movable voxel of no valid instance is ignored when scored).

    ``flat`` M sorted flat indices of ``grid``, ``cls`` M uint8, ``boxes`` [(id, centre (3,) m,
    size (w, l, h) m, rotation 3 x 3)] in ``grid``'s frame. Returns instance ids M uint16."""
    movable = np.flatnonzero(np.isin(cls, OCC_MOVABLE))
    movable_flat = flat[movable]
    owner = np.zeros(len(movable), np.uint16)
    if boxes and len(movable):
        box_centres = np.stack([b[1] for b in boxes])
        covered, which = grid.voxels_in_boxes(
            box_centres, np.stack([np.asarray(b[2]) + 2 * margin for b in boxes]), np.stack([b[3] for b in boxes])
        )
        position = np.minimum(np.searchsorted(movable_flat, covered), len(movable_flat) - 1)
        hit = movable_flat[position] == covered
        position, which = position[hit], which[hit]
        distance = np.linalg.norm(grid.flat_to_centre(movable_flat[position]) - box_centres[which], axis=1)
        # nearest box per voxel: sort by (voxel, distance, id), keep the first of each voxel
        ids = np.array([b[0] for b in boxes])[which]
        order = np.lexsort((ids, distance, position))
        position, ids = position[order], ids[order]
        first = np.concatenate([[True], position[1:] != position[:-1]]) if len(position) else np.zeros(0, bool)
        owner[position[first]] = ids[first]
    instance_ids = np.zeros(len(flat), np.uint16)
    instance_ids[movable] = owner
    return instance_ids
