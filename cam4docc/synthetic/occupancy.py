"""nuScenes-Occupancy labels of the synthetic world: one ``(N, 4)`` int32 array of
``[z, y, x, class]`` rows per key frame, over the 512 x 512 x 40 grid at 0.2 m in that key
frame's LIDAR_TOP frame, with OpenOccupancy's 17 class ids.

Like the real labels (accumulated LiDAR), it covers surfaces and objects whether or not the
cameras see them: one ground layer (driveable / sidewalk / terrain) except under static
structures, building shells (facades and roofs), solid vegetation, poles, barriers, cones and
agents, and a few noise voxels (class 0) in empty space so that the ignore path is exercised.
"""

from __future__ import annotations

import numpy as np

from cam4docc import geometry as geo
from cam4docc.synthetic import catalog as cat
from cam4docc.synthetic.world import BoxSet, RoadLayout

EMPTY = 255
SHELL_MIN_SIZE = 2.0  # metres: static boxes wider than this are voxelised as a shell


def voxelise_frame(boxes: BoxSet, num_static: int, road: RoadLayout, global_from_lidar: np.ndarray,
                   grid: geo.VoxelGrid, rng: np.random.Generator, noise_voxels: int = 40) -> np.ndarray:
    """Occupancy rows ``N x 4`` int32 [iz, iy, ix, class] (one row per occupied voxel) of the
    world ``boxes`` (the first ``num_static`` are static structures) seen from ``global_from_lidar``."""
    lidar_from_global = geo.invert_transform(global_from_lidar)
    nx, ny, nz = grid.shape
    flat_parts, labels = [], []

    # Ground: the layer containing the plane z = 0 (global) in each column.
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    columns = grid.index_to_centre(np.stack([ix.ravel(), iy.ravel(), np.zeros(ix.size)], 1))
    normal = lidar_from_global[:3, :3] @ np.array([0.0, 0.0, 1.0])  # ground normal in the LiDAR frame
    offset = normal @ lidar_from_global[:3, 3]  # plane: normal . p = offset
    ground_z = (offset - normal[0] * columns[:, 0] - normal[1] * columns[:, 1]) / normal[2]
    columns[:, 2] = ground_z
    ground_index = grid.point_to_index(columns)
    in_grid = grid.in_range(ground_index)
    ground_global = geo.transform_points(global_from_lidar, columns[in_grid])
    ground_flat = grid.flatten(ground_index[in_grid])
    ground_class = road.classify(ground_global[:, :2])

    rotation_offset = lidar_from_global[:3, :3]
    centres = geo.transform_points(lidar_from_global, boxes.centres)
    reach = np.linalg.norm(np.maximum(np.abs(centres) - np.asarray(grid.upper), 0), axis=1)
    covered = np.zeros(nx * ny, dtype=bool)  # columns under static structures: ground not seen
    upright = abs(rotation_offset[2, 2] - 1) < 1e-9  # the LiDAR z axis is vertical: fast path
    yaw_offset = float(geo.matrix_to_yaw(rotation_offset))
    for i in np.nonzero(reach <= boxes.radii)[0]:
        static = i < num_static
        hollow = static and min(boxes.sizes[i, 0], boxes.sizes[i, 1]) > SHELL_MIN_SIZE
        if upright:
            yaw = yaw_offset + boxes.yaws[i]
            voxels = geo.voxels_in_upright_box(grid, centres[i], boxes.sizes[i], yaw)
            if static and len(voxels):
                covered[voxels // nz] = True
            if hollow:
                voxels = geo.voxels_in_upright_box(grid, centres[i], boxes.sizes[i], yaw, shell=grid.voxel_size)
        else:
            rotation = rotation_offset @ geo.yaw_to_matrix(boxes.yaws[i])
            voxels = grid.voxels_in_box(centres[i], boxes.sizes[i], rotation)
            if static and len(voxels):
                covered[voxels // nz] = True
            if hollow:
                inner = grid.voxels_in_box(centres[i], boxes.sizes[i] - 2 * grid.voxel_size, rotation)
                voxels = np.setdiff1d(voxels, inner, assume_unique=True)
        if len(voxels) == 0:
            continue
        flat_parts.append(voxels)
        labels.append(boxes.classes[i])

    # Paint in priority order (later wins): noise < ground < statics and agents in box order.
    volume = np.full(grid.num_voxels, EMPTY, dtype=np.uint8)
    if noise_voxels:
        volume[rng.integers(0, grid.num_voxels, size=noise_voxels)] = cat.NOISE
    keep_ground = ~covered[ground_flat // nz]
    volume[ground_flat[keep_ground]] = ground_class[keep_ground]
    for voxels, label in zip(flat_parts, labels):
        volume[voxels] = label
    flat = np.flatnonzero(volume != EMPTY)
    index = grid.unflatten(flat)
    return np.stack([index[:, 2], index[:, 1], index[:, 0], volume[flat]], 1).astype(np.int32)
