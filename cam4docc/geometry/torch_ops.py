"""The same transforms for torch tensors inside models: batched over leading dimensions,
differentiable, on the tensors' own device (meta included). torch is imported lazily so that
importing this module stays light."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only
    from cam4docc.geometry.grid import VoxelGrid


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


def torch_voxel_coordinates(grid: VoxelGrid, points):
    """Points ``... x 3`` (metres, the grid's frame) -> continuous voxel coordinates ``... x 3``:
    ``(p - lower) / voxel_size``, so voxel ``i`` spans [i, i + 1) and ``floor`` gives its index."""
    return (points - points.new_tensor(grid.lower)) / grid.voxel_size


def torch_flat_voxel_index(grid: VoxelGrid, points):
    """Points ``... x 3`` (metres, the grid's frame) -> (flat voxel index ``...`` int64, x-major as
    ``VoxelGrid``, and inside ``...`` bool: the point is finite and in the grid); the index is 0
    where the point is outside."""
    import torch

    nx, ny, nz = grid.shape
    index = torch.floor(torch_voxel_coordinates(grid, points.float())).long()
    inside = (index >= 0).all(-1) & (index < index.new_tensor([nx, ny, nz])).all(-1) & torch.isfinite(points).all(-1)
    flat = (index[..., 0] * ny + index[..., 1]) * nz + index[..., 2]
    return torch.where(inside, flat, torch.zeros_like(flat)), inside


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
