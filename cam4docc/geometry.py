"""The one geometry module: rotations, SE(3) transforms, the nuScenes frame chain, the voxel grid,
boxes. Every other file uses these functions instead of re-deriving a transform.

Conventions
- Quaternions are (w, x, y, z), as nuScenes stores them.
- A transform ``a_from_b`` is a 4 x 4 float64 matrix mapping points in frame b to frame a:
  ``p_a = a_from_b @ p_b``. Compose by matrix product: ``a_from_c = a_from_b @ b_from_c``.
- Boxes follow nuScenes: ``size = (w, l, h)`` metres, the box's x axis along its length,
  y along its width, z up; ``centre`` is the box centre.
- The voxel grid is indexed (X, Y, Z); voxel i has centre ``lower + (i + 0.5) * voxel_size``.
  Flat index = ``(ix * ny + iy) * nz + iz`` (C order of an X x Y x Z array).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import numpy as np

ArrayLike = np.ndarray | Sequence[float]


class GeometryError(ValueError):
    """A pose, rotation or box is not valid (not a rotation, non-finite, ...)."""


# --------------------------------------------------------------------------- rotations
def quaternion_to_matrix(quaternion: ArrayLike) -> np.ndarray:
    """Unit quaternion(s) (w, x, y, z), shape ``... x 4`` -> rotation matrices ``... x 3 x 3``.

    The quaternion is normalised first; a zero or non-finite quaternion raises GeometryError.
    """
    q = np.asarray(quaternion, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(norm < 1e-12):
        raise GeometryError(f"quaternion {q.tolist()} is zero or not finite")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    matrix = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return matrix.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Rotation matrix ``3 x 3`` -> unit quaternion (w, x, y, z) with w >= 0."""
    r = check_rotation(rotation)
    trace = np.trace(r)
    if trace > 0:
        s = np.sqrt(trace + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def matrices_to_quaternions(rotations: np.ndarray) -> np.ndarray:
    """Rotation matrices ``N x 3 x 3`` -> unit quaternions ``N x 4`` (w, x, y, z) with w >= 0;
    the vectorised ``matrix_to_quaternion`` (scipy's, which also re-orthonormalises)."""
    from scipy.spatial.transform import Rotation

    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    if not len(rotations):
        return np.zeros((0, 4))
    q = Rotation.from_matrix(rotations).as_quat()[:, [3, 0, 1, 2]]
    return np.where(q[:, :1] < 0, -q, q)


def yaw_to_quaternion(yaw: float) -> np.ndarray:
    """Rotation of ``yaw`` radians about +z -> quaternion (w, x, y, z)."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def yaw_to_matrix(yaw: float | np.ndarray) -> np.ndarray:
    """Rotation(s) about +z by ``yaw`` radians, shape ``... x 3 x 3``."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    zero, one = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([c, -s, zero, s, c, zero, zero, zero, one], axis=-1).reshape(yaw.shape + (3, 3))


def matrix_to_yaw(rotation: np.ndarray) -> np.ndarray:
    """Heading (radians, about +z) of the x axis of rotation(s) ``... x 3 x 3``."""
    rotation = np.asarray(rotation)
    return np.arctan2(rotation[..., 1, 0], rotation[..., 0, 0])


def wrap_angle(angle: float | np.ndarray) -> np.ndarray:
    """Angle(s) in radians -> the same angle in [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def interpolate_yaw(yaw0: float, yaw1: float, fraction: float) -> float:
    """Yaw between ``yaw0`` (fraction 0) and ``yaw1`` (fraction 1) along the shorter arc."""
    return float(wrap_angle(yaw0 + fraction * wrap_angle(yaw1 - yaw0)))


def check_rotation(rotation: np.ndarray, what: str = "rotation", tol: float = 1e-5) -> np.ndarray:
    """Return ``rotation`` as float64 3 x 3 if it is a proper rotation; else GeometryError."""
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise GeometryError(f"{what}: expected a finite 3 x 3 matrix, got shape {r.shape}")
    if np.abs(r @ r.T - np.eye(3)).max() > tol or abs(np.linalg.det(r) - 1) > tol:
        raise GeometryError(f"{what}: matrix is not a rotation (R R^T != I or det != 1)")
    return r


# --------------------------------------------------------------------------- SE(3)
def make_transform(rotation: ArrayLike, translation: ArrayLike) -> np.ndarray:
    """Rotation (3 x 3 matrix or (w, x, y, z) quaternion) and translation (3,) -> 4 x 4."""
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape == (4,):
        rotation = quaternion_to_matrix(rotation)
    translation = np.asarray(translation, dtype=np.float64)
    if translation.shape != (3,) or not np.all(np.isfinite(translation)):
        raise GeometryError(f"translation must be 3 finite numbers, got {translation.tolist()}")
    transform = np.eye(4)
    transform[:3, :3] = check_rotation(rotation)
    transform[:3, 3] = translation
    return transform


def invert_transform(transform: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) ``... x 4 x 4`` (uses R^T, exact for rotations)."""
    transform = np.asarray(transform, dtype=np.float64)
    rotation_t = np.swapaxes(transform[..., :3, :3], -1, -2)
    inverse = np.zeros_like(transform)
    inverse[..., :3, :3] = rotation_t
    inverse[..., :3, 3] = -(rotation_t @ transform[..., :3, 3:4])[..., 0]
    inverse[..., 3, 3] = 1.0
    return inverse


def compose(*transforms: np.ndarray) -> np.ndarray:
    """``compose(a_from_b, b_from_c, ...)`` -> ``a_from_...``: the matrix product, left to right."""
    result = np.eye(4)
    for transform in transforms:
        result = result @ np.asarray(transform, dtype=np.float64)
    return result


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``a_from_b`` (4 x 4) to points ``N x 3`` in frame b -> ``N x 3`` in frame a."""
    points = np.asarray(points)
    transform = np.asarray(transform, dtype=np.float64)
    return points @ transform[:3, :3].T.astype(points.dtype, copy=False) + transform[:3, 3].astype(
        points.dtype, copy=False
    )


def transform_to_pose_vector(transform: np.ndarray) -> np.ndarray:
    """4 x 4 -> 6-DoF vector (tx, ty, tz [m], roll, pitch, yaw [rad]), rotation as intrinsic
    z-y-x (yaw, pitch, roll) Euler angles. Used for the pose channels of OCFNet."""
    r = check_rotation(np.asarray(transform)[:3, :3])
    pitch = np.arcsin(np.clip(-r[2, 0], -1.0, 1.0))
    roll = np.arctan2(r[2, 1], r[2, 2])
    yaw = np.arctan2(r[1, 0], r[0, 0])
    return np.array([*np.asarray(transform)[:3, 3], roll, pitch, yaw])


# --------------------------------------------------------------------------- nuScenes chain
def pose_record_to_transform(record: Mapping, what: str = "pose record") -> np.ndarray:
    """A nuScenes ``ego_pose`` (-> global_from_ego) or ``calibrated_sensor`` (-> ego_from_sensor)
    record with ``rotation`` (w, x, y, z) and ``translation`` -> 4 x 4."""
    try:
        return make_transform(record["rotation"], record["translation"])
    except (KeyError, GeometryError) as error:
        token = record.get("token", "?") if isinstance(record, Mapping) else "?"
        raise GeometryError(f"{what} {token}: {error}") from error


def global_from_sensor(ego_pose: Mapping, calibrated_sensor: Mapping) -> np.ndarray:
    """global <- ego <- sensor for one nuScenes sample_data."""
    return pose_record_to_transform(ego_pose, "ego_pose") @ pose_record_to_transform(
        calibrated_sensor, "calibrated_sensor"
    )


def project_to_image(points_camera: np.ndarray, intrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points ``N x 3`` in a camera frame (z forward, metres) and 3 x 3 intrinsics ->
    pixel coordinates ``N x 2`` (u right, v down) and depth ``N`` (metres, may be <= 0)."""
    points_camera = np.asarray(points_camera, dtype=np.float64)
    depth = points_camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = points_camera @ np.asarray(intrinsic, dtype=np.float64).T
        pixels = uvw[:, :2] / uvw[:, 2:3]
    return pixels, depth


# --------------------------------------------------------------------------- torch (batched)
# The same transforms for torch tensors inside models: batched over leading dimensions,
# differentiable, on the tensors' own device (meta included). torch is imported lazily so that
# importing this module stays light.
def torch_transform_points(transform, points):
    """Apply ``a_from_b`` transforms ``... x 4 x 4`` to points ``... x P x 3`` (frame b, metres)
    -> ``... x P x 3`` in frame a. Leading dimensions broadcast; torch tensors."""
    return points @ transform[..., :3, :3].transpose(-1, -2) + transform[..., None, :3, 3]


def torch_invert_transform(transform):
    """Inverse of rigid transforms ``... x 4 x 4`` (torch tensors; R^T, exact for rotations)."""
    import torch

    rotation_t = transform[..., :3, :3].transpose(-1, -2)
    top = torch.cat([rotation_t, -(rotation_t @ transform[..., :3, 3:4])], dim=-1)
    bottom = transform.new_zeros(transform.shape[:-2] + (1, 4))
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def torch_unproject(pixels, depth, intrinsics):
    """Pixels ``... x P x 2`` (u right, v down; pixel centres at integers) at depths ``... x P``
    (metres along the camera z axis) through intrinsics ``... x 3 x 3`` -> camera-frame points
    ``... x P x 3`` (metres, z forward). The inverse of ``project_to_image``."""
    import torch

    fx, fy = intrinsics[..., 0, 0, None], intrinsics[..., 1, 1, None]
    cx, cy, skew = intrinsics[..., 0, 2, None], intrinsics[..., 1, 2, None], intrinsics[..., 0, 1, None]
    y = (pixels[..., 1] - cy) / fy
    x = (pixels[..., 0] - cx - skew * y) / fx
    return torch.stack(torch.broadcast_tensors(x * depth, y * depth, depth), dim=-1)


def torch_voxel_coordinates(grid: "VoxelGrid", points):
    """Points ``... x 3`` (metres, the grid's frame) -> continuous voxel coordinates ``... x 3``:
    ``(p - lower) / voxel_size``, so voxel ``i`` spans [i, i + 1) and ``floor`` gives its index."""
    return (points - points.new_tensor(grid.lower)) / grid.voxel_size


def torch_range_image_pixels(points, shape: tuple[int, int], fov_degrees: tuple[float, float]):
    """Spherical (range-image) projection about the frame's origin. Points ``... x P x 3``
    (metres; x forward, y left, z up) -> (row ``... x P`` int64, column ``... x P`` int64, range
    ``... x P`` metres, inside ``... x P`` bool). ``shape`` = (H_r, W_r) pixels; rows span the
    elevation ``fov_degrees`` = (down, up) from up (row 0) to down; column 0 starts at yaw +pi
    (behind, turning left to right through the front, x forward at W_r / 2). ``inside``: the
    elevation is within the field of view and the range > 0. The inverse of
    ``torch_range_image_directions`` at pixel centres."""
    import torch

    height, width = shape
    down, up = (math.radians(a) for a in fov_degrees)
    distance = torch.linalg.vector_norm(points, dim=-1)
    yaw = torch.atan2(points[..., 1], points[..., 0])
    pitch = torch.asin((points[..., 2] / distance.clamp_min(1e-9)).clamp(-1.0, 1.0))
    row_f = (up - pitch) / (up - down) * height
    column = torch.floor((0.5 * (1.0 - yaw / math.pi)) * width).long().clamp(0, width - 1)
    inside = (distance > 0) & (row_f >= 0) & (row_f < height)
    row = torch.floor(row_f).long().clamp(0, height - 1)
    return row, column, distance, inside


def torch_range_image_directions(shape: tuple[int, int], fov_degrees: tuple[float, float], device=None):
    """Unit ray directions ``H_r x W_r x 3`` through the range-image pixel centres (the layout of
    ``torch_range_image_pixels``); range r at pixel (i, j) is the point r x directions[i, j]."""
    import torch

    height, width = shape
    down, up = (math.radians(a) for a in fov_degrees)
    pitch = up - (torch.arange(height, device=device, dtype=torch.float32) + 0.5) / height * (up - down)
    yaw = math.pi * (1.0 - 2.0 * (torch.arange(width, device=device, dtype=torch.float32) + 0.5) / width)
    pitch, yaw = torch.meshgrid(pitch, yaw, indexing="ij")
    return torch.stack([pitch.cos() * yaw.cos(), pitch.cos() * yaw.sin(), pitch.sin()], dim=-1)


# --------------------------------------------------------------------------- voxel grid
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


# --------------------------------------------------------------------------- boxes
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
