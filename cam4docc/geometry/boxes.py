"""Boxes (nuScenes ``size = (w, l, h)``, x along the length): corners, lattices, point tests,
ray intersection, BEV overlap and upright-box voxels."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from cam4docc.errors import GeometryError
from cam4docc.geometry.rotations import ArrayLike

if TYPE_CHECKING:  # annotations only: grid.py imports this module
    from cam4docc.geometry.grid import VoxelGrid


def box_corners(centre: ArrayLike, size: ArrayLike, rotation: np.ndarray) -> np.ndarray:
    """The 8 corners ``8 x 3`` (metres) of a box with ``size`` = (w, l, h), its x axis along l.

    Order: x-sign, y-sign, z-sign over {+,-}^3 in binary order (+++ first)."""
    w, l, h = np.asarray(size, dtype=np.float64)
    signs = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=np.float64)
    local = signs * np.array([l / 2, w / 2, h / 2])
    return local @ np.asarray(rotation, dtype=np.float64).T + np.asarray(centre, dtype=np.float64)


def box_sample_points(centre: ArrayLike, size: ArrayLike, rotation: np.ndarray, per_axis: int = 5) -> np.ndarray:
    """A regular lattice of ``per_axis**3 x 3`` points (metres) filling a box with ``size`` =
    (w, l, h), its x axis along l; the points sit at cell centres, so all lie strictly inside.
    Used to measure what fraction of a box projects into the camera images."""
    if per_axis < 1:
        raise GeometryError(f"box_sample_points: per_axis must be >= 1, got {per_axis}")
    w, l, h = np.asarray(size, dtype=np.float64)
    steps = (np.arange(per_axis) + 0.5) / per_axis - 0.5  # in (-0.5, 0.5)
    grid = np.stack(np.meshgrid(steps * l, steps * w, steps * h, indexing="ij"), axis=-1).reshape(-1, 3)
    return grid @ np.asarray(rotation, dtype=np.float64).T + np.asarray(centre, dtype=np.float64)


def points_in_box(
    points: np.ndarray, centre: ArrayLike, size: ArrayLike, rotation: np.ndarray, margin: float = 0.0
) -> np.ndarray:
    """Mask ``N`` of points ``N x 3`` inside the oriented box (boundary inclusive, ``margin``
    metres added on every side). ``size`` = (w, l, h), ``rotation`` box -> points' frame."""
    local = (np.asarray(points, dtype=np.float64) - np.asarray(centre, dtype=np.float64)) @ np.asarray(
        rotation, dtype=np.float64
    )
    w, l, h = np.asarray(size, dtype=np.float64)
    half = np.array([l / 2, w / 2, h / 2]) + margin
    return np.all(np.abs(local) <= half, axis=1)


def ray_box_intersection(
    origins: np.ndarray, directions: np.ndarray, centre: ArrayLike, size: ArrayLike, rotation: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First entry of rays into an oriented box (slab test), vectorised over rays.

    ``origins`` ``R x 3`` (or ``3``) and ``directions`` ``R x 3`` (any length > 0) in one frame,
    the box ``centre`` (3,) metres, ``size`` = (w, l, h) metres, ``rotation`` 3 x 3 box -> that frame.
    Returns ``t`` ``R`` (ray parameter of the entry point, in units of the direction's length;
    ``inf`` where the ray misses, or starts inside the box), ``face`` ``R`` int (entry face:
    ``2 * axis + (1 if on the + side)``, axis 0 = box x/length, 1 = y/width, 2 = z; -1 on a miss) and
    ``local`` ``R x 3`` (entry point in box coordinates, metres; undefined on a miss).
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    origins_local = (np.asarray(origins, dtype=np.float64) - np.asarray(centre, dtype=np.float64)) @ rotation
    directions_local = np.asarray(directions, dtype=np.float64) @ rotation
    w, l, h = np.asarray(size, dtype=np.float64)
    half = np.array([l / 2, w / 2, h / 2])
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # A ray parallel to a slab gets a tiny direction: its slab interval becomes (-inf, inf)
        # if it runs inside the slab and is empty otherwise, as it should.
        inverse = 1.0 / np.where(directions_local == 0, 1e-300, directions_local)
        t_low = (-half - origins_local) * inverse
        t_high = (half - origins_local) * inverse
    t_near_axis = np.minimum(t_low, t_high)
    axis = np.argmax(t_near_axis, axis=-1)
    rows = np.arange(len(axis))
    t_near = t_near_axis[rows, axis]
    t_far = np.maximum(t_low, t_high).min(axis=-1)
    hit = (t_near <= t_far) & (t_near > 0)
    t = np.where(hit, t_near, np.inf)
    local = origins_local + np.where(hit, t_near, 0.0)[:, None] * directions_local
    face = np.where(hit, 2 * axis + (directions_local[rows, axis] < 0), -1)
    return t, face, local


def boxes_overlap_bev(
    centre_a: np.ndarray, size_a: np.ndarray, yaw_a: np.ndarray,
    centre_b: np.ndarray, size_b: np.ndarray, yaw_b: np.ndarray,
) -> np.ndarray:
    """Whether yawed rectangles overlap in the x-y plane (separating-axis test), broadcast.

    ``centre_*`` ``... x 2`` metres, ``size_*`` ``... x 2`` = (w, l) metres (l along the heading),
    ``yaw_*`` ``...`` radians. All leading shapes broadcast together; returns a bool array of
    that shape (touching rectangles count as overlapping).
    """
    centre_a, centre_b = np.asarray(centre_a, dtype=np.float64), np.asarray(centre_b, dtype=np.float64)
    size_a, size_b = np.asarray(size_a, dtype=np.float64), np.asarray(size_b, dtype=np.float64)
    yaw_a, yaw_b = np.asarray(yaw_a, dtype=np.float64), np.asarray(yaw_b, dtype=np.float64)

    def axes(yaw):  # unit length and width directions, ... x 2 x 2
        c, s = np.cos(yaw), np.sin(yaw)
        return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)

    axes_a, axes_b = axes(yaw_a), axes(yaw_b)
    half_a = size_a[..., ::-1] / 2  # (l/2, w/2) along (heading, normal)
    half_b = size_b[..., ::-1] / 2
    offset = centre_b - centre_a
    separated = np.zeros(np.broadcast_shapes(offset.shape[:-1], yaw_a.shape, yaw_b.shape), dtype=bool)
    for axis in (axes_a[..., 0, :], axes_a[..., 1, :], axes_b[..., 0, :], axes_b[..., 1, :]):
        radius_a = half_a[..., 0] * np.abs(np.sum(axes_a[..., 0, :] * axis, -1)) + half_a[..., 1] * np.abs(
            np.sum(axes_a[..., 1, :] * axis, -1)
        )
        radius_b = half_b[..., 0] * np.abs(np.sum(axes_b[..., 0, :] * axis, -1)) + half_b[..., 1] * np.abs(
            np.sum(axes_b[..., 1, :] * axis, -1)
        )
        separated |= np.abs(np.sum(offset * axis, -1)) > radius_a + radius_b
    return ~separated


def voxels_in_upright_box(
    grid: VoxelGrid, centre: ArrayLike, size: ArrayLike, yaw: float, shell: float | None = None
) -> np.ndarray:
    """Sorted flat indices of the voxels of ``grid`` whose centres lie inside an upright box
    (rotated by ``yaw`` radians about the grid's z axis only): the same set as
    ``grid.voxels_in_box(centre, size, yaw_to_matrix(yaw))`` at a cost that grows with the box's
    footprint, not its volume. ``centre`` (3,) and ``size`` (w, l, h) in metres. With ``shell``
    (metres), only voxels within ``shell`` of the box surface are kept (a hollow box).
    """
    centre = np.asarray(centre, dtype=np.float64)
    w, l, h = np.asarray(size, dtype=np.float64)
    nx, ny, nz = grid.shape
    lower, step = np.asarray(grid.lower), grid.voxel_size
    reach = np.hypot(w, l) / 2
    lo = np.maximum(grid.point_to_index(centre - reach)[:2], 0)
    hi = np.minimum(grid.point_to_index(centre + reach)[:2], np.array([nx, ny]) - 1)
    z_lo = max(int(np.ceil((centre[2] - h / 2 - lower[2]) / step - 0.5)), 0)
    z_hi = min(int(np.floor((centre[2] + h / 2 - lower[2]) / step - 0.5)), nz - 1)
    if np.any(hi < lo) or z_hi < z_lo:
        return np.zeros(0, dtype=np.int64)
    ix, iy = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
    ix, iy = ix.ravel(), iy.ravel()
    dx = lower[0] + (ix + 0.5) * step - centre[0]
    dy = lower[1] + (iy + 0.5) * step - centre[1]
    c, s = np.cos(yaw), np.sin(yaw)
    along, across = np.abs(dx * c + dy * s), np.abs(-dx * s + dy * c)
    inside = (along <= l / 2) & (across <= w / 2)
    ix, iy, along, across = ix[inside], iy[inside], along[inside], across[inside]
    iz = np.arange(z_lo, z_hi + 1)
    keep = np.ones((len(ix), len(iz)), dtype=bool)
    if shell is not None:
        z = lower[2] + (iz + 0.5) * step - centre[2]
        core_xy = (along < l / 2 - shell) & (across < w / 2 - shell)
        core_z = np.abs(z) < h / 2 - shell
        keep = ~(core_xy[:, None] & core_z[None, :])
    flat = ((ix * ny + iy) * nz)[:, None] + iz[None, :]
    return flat[keep]
