"""Rotations: quaternions (w, x, y, z), matrices, yaw angles."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from cam4docc.errors import GeometryError

ArrayLike = np.ndarray | Sequence[float]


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
