"""Voxels made light enough for a browser: merged into cubes, with hidden interiors dropped.

A full 512 x 512 x 40 frame can hold a million occupied voxels (a ground sheet and buildings);
a WebGL scatter stays responsive up to about 10^5 markers. ``merge_frames`` brings every frame
under a budget by (1) keeping only the surface, the cubes with at least one free face-neighbour
(an opaque solid looks the same without its inside), and (2) if that is not enough, merging
voxels into cubes of s x s x s voxels (s = 2, 4, 8), a cube occupied when any of its voxels is.
Frames share one list of cubes (their union) and say by a mask which of them they show.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cam4docc.geometry import VoxelGrid

#: Cube edges tried, in voxels, smallest first.
CUBE_SIZES = (1, 2, 4, 8)


@dataclasses.dataclass
class MergedFrames:
    """Cubes of ``size`` voxels shown over the frames t = 0..T-1.

    cubes: int64 (N x 3) cube indices (voxel index // size), sorted, unique: the union over frames.
    shown: bool (T x N): which cubes frame t shows.
    values: int64 (N,) a value per cube (its first voxel's, e.g. an instance id), or None.
    size: the cube edge in voxels (1 = the voxels themselves).
    sampled: True when even the largest cubes exceeded the budget and cubes were left out at random.
    """

    cubes: np.ndarray
    shown: np.ndarray
    values: np.ndarray | None
    size: int
    sampled: bool = False

    def centres(self, grid: VoxelGrid) -> np.ndarray:
        """Cube centres ``N x 3`` in metres."""
        return np.asarray(grid.lower) + (self.cubes + 0.5) * self.size * grid.voxel_size


def cube_ids(flat: np.ndarray, grid: VoxelGrid, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat voxel indices ``M`` -> (sorted unique flat cube ids ``K``, index ``K`` of each cube's
    first voxel in ``flat``) on the grid of cubes of ``size`` voxels."""
    cubes = grid.unflatten(flat) // size
    shape = -(-np.asarray(grid.shape) // size)
    ids = (cubes[:, 0] * shape[1] + cubes[:, 1]) * shape[2] + cubes[:, 2]
    return np.unique(ids, return_index=True)


def surface(ids: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """Boolean ``K``: which of the sorted flat cube ids ``K`` (on a grid of ``shape`` cubes) have a
    face-neighbour that is free or outside the grid."""
    exposed = np.zeros(len(ids), dtype=bool)
    if len(ids) == 0:
        return exposed
    index = np.stack(np.unravel_index(ids, tuple(shape)), axis=-1)
    strides = (shape[1] * shape[2], shape[2], 1)
    for axis in range(3):
        for step in (1, -1):
            inside = (index[:, axis] + step >= 0) & (index[:, axis] + step < shape[axis])
            neighbour = ids + step * strides[axis]  # sorted like ids, so the search runs in order
            position = np.minimum(np.searchsorted(ids, neighbour), len(ids) - 1)
            exposed |= ~(inside & (ids[position] == neighbour))
    return exposed


def surface_cubes(flat: np.ndarray, grid: VoxelGrid, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(sorted flat ids ``K`` of the surface cubes of ``size`` voxels holding the voxels ``flat``,
    index ``K`` into ``flat`` of each cube's first voxel)."""
    ids, first = cube_ids(np.asarray(flat, dtype=np.int64), grid, size)
    keep = surface(ids, -(-np.asarray(grid.shape) // size))
    return ids[keep], first[keep]


def merge_frames(frames: list[np.ndarray], grid: VoxelGrid, budget: int,
                 values: list[np.ndarray] | None = None, seed: int = 0) -> MergedFrames:
    """The surface cubes of each frame, with the smallest cube size at which no frame shows more
    than ``budget`` cubes.

    frames: per frame t, int64 (M_t,) flat voxel indices; values: per frame (M_t,) ints or None.
    """
    fullest = int(np.argmax([len(flat) for flat in frames])) if frames else 0
    for size in CUBE_SIZES:
        shape = -(-np.asarray(grid.shape) // size)
        fullest_surface = surface_cubes(frames[fullest], grid, size) if frames else None
        if size != CUBE_SIZES[-1] and fullest_surface is not None and len(fullest_surface[0]) > budget:
            continue  # the fullest frame alone is over the budget: the others need not be looked at
        per_frame = []
        for t, flat in enumerate(frames):
            if t and values is None and np.array_equal(flat, frames[t - 1]):  # static GSO: the same again
                per_frame.append(per_frame[-1])
                continue
            ids, first = fullest_surface if t == fullest else surface_cubes(flat, grid, size)
            per_frame.append((ids, None if values is None else np.asarray(values[t])[first]))
        if max((len(ids) for ids, _ in per_frame), default=0) <= budget:
            return _union(per_frame, shape, size, sampled=False)
    rng = np.random.default_rng(seed)
    sampled = []
    for ids, vals in per_frame:
        keep = np.sort(rng.choice(len(ids), min(budget, len(ids)), replace=False))
        sampled.append((ids[keep], None if vals is None else vals[keep]))
    return _union(sampled, shape, CUBE_SIZES[-1], sampled=True)


def _union(per_frame: list[tuple[np.ndarray, np.ndarray | None]], shape: np.ndarray, size: int,
           sampled: bool) -> MergedFrames:
    """One sorted list of the frames' cubes, a mask per frame, each cube's value from its first frame."""
    all_ids = np.concatenate([ids for ids, _ in per_frame]) if per_frame else np.zeros(0, np.int64)
    union, first = np.unique(all_ids, return_index=True)
    shown = np.stack([np.isin(union, ids, assume_unique=True) for ids, _ in per_frame]) if per_frame else \
        np.zeros((0, 0), bool)
    values = None
    if per_frame and per_frame[0][1] is not None:
        values = np.concatenate([vals for _, vals in per_frame]).astype(np.int64)[first]
    cubes = np.stack(np.unravel_index(union, tuple(shape)), axis=-1).astype(np.int64)
    return MergedFrames(cubes, shown, values, size, sampled)
