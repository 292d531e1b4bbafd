"""SE(3) transforms ``a_from_b`` (4 x 4, float64), the nuScenes frame chain and the pinhole projection."""

from __future__ import annotations

from typing import Mapping

import numpy as np

from cam4docc.errors import GeometryError
from cam4docc.geometry.rotations import ArrayLike, check_rotation, quaternion_to_matrix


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
