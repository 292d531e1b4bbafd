"""The voxel grid: indices, centres, flat indices and the voxels of a box."""

from __future__ import annotations

import dataclasses

import numpy as np

from cam4docc.errors import GeometryError
from cam4docc.geometry.boxes import box_corners, points_in_box
from cam4docc.geometry.rotations import ArrayLike


@dataclasses.dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned voxel grid. ``lower``/``upper`` in metres, ``voxel_size`` in metres.

    Default: the Cam4DOcc grid, x, y in [-51.2, 51.2), z in [-5, 3), 0.2 m -> 512 x 512 x 40.
    """

    lower: tuple[float, float, float] = (-51.2, -51.2, -5.0)
    upper: tuple[float, float, float] = (51.2, 51.2, 3.0)
    voxel_size: float = 0.2

    def __post_init__(self) -> None:
        extent = np.asarray(self.upper) - np.asarray(self.lower)
        cells = extent / self.voxel_size
        if np.any(extent <= 0) or np.abs(cells - np.round(cells)).max() > 1e-6:
            raise GeometryError(f"grid {self}: extent must be positive and a multiple of voxel_size")

    @classmethod
    def from_config(cls, config) -> "VoxelGrid":
        """From a ``cam4docc.config.GridConfig`` (or anything with lower/upper/voxel_size)."""
        return cls(tuple(config.lower), tuple(config.upper), float(config.voxel_size))

    @property
    def shape(self) -> tuple[int, int, int]:
        extent = (np.asarray(self.upper) - np.asarray(self.lower)) / self.voxel_size
        return tuple(int(round(v)) for v in extent)

    @property
    def num_voxels(self) -> int:
        nx, ny, nz = self.shape
        return nx * ny * nz

    def coarsen(self, factor: int | tuple[int, int, int]) -> "VoxelGrid":
        """The same range at ``factor`` times larger voxels (isotropic factors only)."""
        factors = np.broadcast_to(np.asarray(factor), (3,))
        if len(set(factors.tolist())) != 1:
            raise GeometryError("coarsen: only isotropic factors are supported")
        coarse = VoxelGrid(self.lower, self.upper, self.voxel_size * int(factors[0]))
        if any(f * c != s for f, c, s in zip(factors, coarse.shape, self.shape)):
            raise GeometryError(f"coarsen: {self.shape} is not divisible by {factor}")
        return coarse

    def index_to_centre(self, index: np.ndarray) -> np.ndarray:
        """Integer voxel indices ``N x 3`` -> voxel centres ``N x 3`` (metres)."""
        return np.asarray(self.lower) + (np.asarray(index, dtype=np.float64) + 0.5) * self.voxel_size

    def point_to_index(self, points: np.ndarray) -> np.ndarray:
        """Points ``N x 3`` (metres) -> the integer indices of the voxels containing them
        (``N x 3`` int64; may be out of range, see ``in_range``)."""
        return np.floor((np.asarray(points, dtype=np.float64) - np.asarray(self.lower)) / self.voxel_size).astype(
            np.int64
        )

    def in_range(self, index: np.ndarray) -> np.ndarray:
        """Boolean mask ``N`` of indices ``N x 3`` that lie inside the grid."""
        index = np.asarray(index)
        return np.all((index >= 0) & (index < np.asarray(self.shape)), axis=-1)

    def flatten(self, index: np.ndarray) -> np.ndarray:
        """Indices ``N x 3`` (in range) -> flat indices ``N`` (int64, C order)."""
        index = np.asarray(index, dtype=np.int64)
        _, ny, nz = self.shape
        return (index[:, 0] * ny + index[:, 1]) * nz + index[:, 2]

    def unflatten(self, flat: np.ndarray) -> np.ndarray:
        """Flat indices ``N`` -> indices ``N x 3`` (int64)."""
        return np.stack(np.unravel_index(np.asarray(flat, dtype=np.int64), self.shape), axis=-1)

    def flat_to_centre(self, flat: np.ndarray) -> np.ndarray:
        """Flat indices ``N`` -> voxel centres ``N x 3`` (metres)."""
        return self.index_to_centre(self.unflatten(flat))

    def voxels_in_box(
        self, centre: ArrayLike, size: ArrayLike, rotation: np.ndarray, mode: str = "oriented"
    ) -> np.ndarray:
        """Sorted flat indices (int64) of the voxels of this grid covered by a box.

        ``centre`` (3,) metres and ``rotation`` (3 x 3, box -> grid frame) place the box,
        ``size`` = (w, l, h) metres. ``mode="oriented"``: voxels whose centres lie inside the
        oriented box. ``mode="hull"``: every voxel between the min and max of the box's 8
        corners (the axis-aligned hull the reference implementation used).
        Only voxels near the box are tested, so cost grows with the box, not the grid.
        """
        corners = box_corners(centre, size, rotation)
        lo = np.maximum(self.point_to_index(corners.min(axis=0)), 0)
        hi = np.minimum(self.point_to_index(corners.max(axis=0)), np.asarray(self.shape) - 1)
        if np.any(hi < lo):
            return np.zeros(0, dtype=np.int64)
        axes = [np.arange(lo[d], hi[d] + 1) for d in range(3)]
        index = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        if mode == "oriented":
            index = index[points_in_box(self.index_to_centre(index), centre, size, rotation)]
        elif mode != "hull":
            raise GeometryError(f"voxels_in_box: unknown mode {mode!r} (oriented | hull)")
        return self.flatten(index)  # meshgrid 'ij' order is already C order, hence sorted

    def voxels_in_boxes(
        self, centres: np.ndarray, sizes: np.ndarray, rotations: np.ndarray, mode: str = "oriented"
    ) -> tuple[np.ndarray, np.ndarray]:
        """``voxels_in_box`` for K boxes at once, vectorised over vertical voxel columns.

        ``centres`` K x 3 and ``sizes`` K x 3 (w, l, h) metres, ``rotations`` K x 3 x 3 (box ->
        grid). Returns flat indices M (int64) and the box of each, M (int64), sorted by
        (box, flat index); a voxel inside two boxes is listed twice. A convex box cuts each
        vertical line in one interval, so each column's covered z range is solved in closed
        form instead of testing every voxel: cost grows with the boxes' footprint."""
        centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        sizes = np.asarray(sizes, dtype=np.float64).reshape(-1, 3)
        rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
        if mode not in ("oriented", "hull"):
            raise GeometryError(f"voxels_in_boxes: unknown mode {mode!r} (oriented | hull)")
        empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
        if not len(centres):
            return empty
        half = sizes[:, [1, 0, 2]] / 2  # half extents along the box's x (length), y (width), z
        signs = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=np.float64)
        corners = np.einsum("kcj,kij->kci", signs[None] * half[:, None], rotations) + centres[:, None]
        shape = np.asarray(self.shape)
        lo = np.maximum(self.point_to_index(corners.min(axis=1)), 0)
        hi = np.minimum(self.point_to_index(corners.max(axis=1)), shape - 1)
        count = np.where(np.all(hi >= lo, axis=1), (hi[:, 0] - lo[:, 0] + 1) * (hi[:, 1] - lo[:, 1] + 1), 0)
        if count.sum() == 0:
            return empty
        # every candidate column (box k, ix, iy), boxes in order, columns in C order
        box = np.repeat(np.arange(len(centres)), count)
        local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        ny = hi[box, 1] - lo[box, 1] + 1
        ix, iy = lo[box, 0] + local // ny, lo[box, 1] + local % ny
        z_lo, z_hi = lo[box, 2], hi[box, 2]
        if mode == "oriented":
            dx = self.lower[0] + (ix + 0.5) * self.voxel_size - centres[box, 0]
            dy = self.lower[1] + (iy + 0.5) * self.voxel_size - centres[box, 1]
            low, high = np.full(len(box), -np.inf), np.full(len(box), np.inf)
            for axis in range(3):  # |u . (p - c)| <= h along each box axis u, linear in z
                u = rotations[box, :, axis]
                offset, slope, h = u[:, 0] * dx + u[:, 1] * dy, u[:, 2], half[box, axis]
                with np.errstate(divide="ignore", invalid="ignore"):
                    a, b = (-h - offset) / slope, (h - offset) / slope
                flat_axis, inside = slope == 0, np.abs(offset) <= h  # axis horizontal: all z or none
                a_lo = np.where(flat_axis, np.where(inside, -np.inf, np.inf), np.minimum(a, b))
                a_hi = np.where(flat_axis, np.where(inside, np.inf, -np.inf), np.maximum(a, b))
                low, high = np.maximum(low, a_lo), np.minimum(high, a_hi)
            base = (centres[box, 2] - self.lower[2]) / self.voxel_size - 0.5
            with np.errstate(invalid="ignore"):
                first = np.ceil(base + low / self.voxel_size)
                last = np.floor(base + high / self.voxel_size)
            z_lo = np.maximum(z_lo, np.nan_to_num(first, neginf=-1, posinf=shape[2])).astype(np.int64)
            z_hi = np.minimum(z_hi, np.nan_to_num(last, neginf=-1, posinf=shape[2])).astype(np.int64)
        run = np.maximum(z_hi - z_lo + 1, 0)
        column = np.repeat(np.arange(len(box)), run)
        iz = z_lo[column] + np.arange(run.sum()) - np.repeat(np.cumsum(run) - run, run)
        flat = (ix[column] * shape[1] + iy[column]) * shape[2] + iz
        return flat.astype(np.int64), box[column]
