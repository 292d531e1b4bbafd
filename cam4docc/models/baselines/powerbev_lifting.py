"""PowerBEV-3D: PowerBEV's BEV instances lifted into the 512 x 512 x 40 grid as the reference does
(github haomo-ai/Cam4DOcc, ``other_baselines/lifted_2d/eval_lifted_2d.py``), written for our package.

Per frame: the BEV instance map (200 x 200 cells of 0.5 m over +-50 m, ego frame) is
nearest-upsampled to 500 x 500 cells of 0.2 m; every cell with an instance becomes the points
(i, j, k) x 0.2 m + (-50, -50, 0) for the height indices k = -1..8 (z -0.2..1.6 m above the ego
origin; ``model.powerbev.lift_heights``, ``lift_voxel``), taken into the LiDAR frame by the
inverse LiDAR calibration and re-voxelised into the full grid (index = (p - lower) / 0.2 truncated
toward zero). A voxel is GMO where any point lands. The baseline's +-50 m range and fixed heights
are its own: nothing beyond 50 m or outside that height band is ever predicted.

The arithmetic follows the reference's dtypes (its points are stored in float32 between the
float64 steps), so that points on a voxel boundary fall where its do. Points off the full grid
are dropped (on the standard +-51.2 m grid there are none with nuScenes' calibration; the
reference's numpy indexing would wrap a negative index around, or fail).

Beyond the reference (which scores occupancy only): each lifted voxel carries its BEV cell's
instance id and backward flow (BEV cells -> metres, turned into the LiDAR frame, z = 0); where
points of several cells meet, the last one written wins, in the reference's order.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from cam4docc import geometry


def lift_frame(instances: torch.Tensor, lidar_from_ego: np.ndarray, grid: geometry.VoxelGrid,
               voxel: float = 0.2, heights: tuple[int, int] = (-1, 9), lower: tuple[float, float] = (-50.0, -50.0),
               flow: torch.Tensor | None = None, cell: tuple[float, float] = (0.5, 0.5)) -> dict[str, np.ndarray]:
    """One frame: BEV ids ``H x W`` (0 none; ego frame, rows along x) -> ``flat`` voxel indices of
    the full ``grid`` (sorted, unique) with their ``instance`` ids and, when ``flow`` ``2 x H x W``
    (BEV cells; channel 0 along Y, 1 along X) is given, ``flow`` ``M x 3`` metres (LiDAR frame).

    ``lower``: the BEV grid's lower x, y edges (metres); the upsampled size is its extent / ``voxel``."""
    h, w = instances.shape
    size = (int(round(h * cell[0] / voxel)), int(round(w * cell[1] / voxel)))
    fine = F.interpolate(instances[None, None].float(), size=list(size), mode="nearest")[0, 0]
    rows, cols = torch.nonzero(fine != 0, as_tuple=True)
    ids = fine[rows, cols]
    k = torch.arange(*heights, dtype=torch.float32)
    # the reference's order: heights outer, cells (row-major) inner
    cells = torch.stack([rows.float(), cols.float()], -1)
    points = torch.cat([cells.repeat(len(k), 1), k.repeat_interleave(len(rows))[:, None]], -1).numpy()
    scale, shift = np.full(3, voxel), np.array([lower[0], lower[1], 0.0])
    ego = np.ones((len(points), 4), np.float32)
    ego[:, :3] = points * scale + shift  # stored in float32, as the reference's array
    lidar = np.ones((len(points), 4), np.float32)
    lidar[:, :3] = (lidar_from_ego @ ego.T).T[:, :3]
    index = np.ones((len(points), 4), np.float32)
    index[:, :3] = (lidar[:, :3] - np.asarray(grid.lower)[None]) / grid.voxel_size
    index = index[:, :3].astype(int)
    shape = np.asarray(grid.shape)
    kept = ((index >= 0) & (index < shape)).all(1)  # all of them on the +-51.2 m grid (module docstring)
    index, ids = index[kept], np.tile(ids.numpy(), len(k))[kept]
    flat = (index[:, 0] * shape[1] + index[:, 1]) * shape[2] + index[:, 2]
    # the last write of a voxel wins: unique over the reversed order keeps each voxel's last point
    order = len(flat) - 1 - np.unique(flat[::-1], return_index=True)[1]
    flat_unique = flat[order]
    result = {"flat": flat_unique.astype(np.int64),
              "instance": ids[order].astype(np.int32)}
    if flow is not None:
        fine_flow = F.interpolate(flow[None].float(), size=list(size), mode="nearest")[0]
        planar = torch.stack([fine_flow[1, rows, cols] * cell[0], fine_flow[0, rows, cols] * cell[1]], -1)
        planar = np.asarray(planar, np.float64)  # ego x, y metres
        vectors = np.concatenate([planar, np.zeros((len(planar), 1))], 1) @ lidar_from_ego[:3, :3].T
        result["flow"] = np.tile(vectors, (len(k), 1))[kept][order].astype(np.float32)
    return result


def lift_forecast(instances: torch.Tensor, flow: torch.Tensor, lidar_from_ego: np.ndarray, grid: geometry.VoxelGrid,
                  cfg) -> list[dict[str, np.ndarray]]:
    """PowerBEV's instances ``S x H x W`` and flow ``S x 2 x H x W`` of frames t = -1..Nf -> the
    lifted frames t = 0..Nf (``lift_frame``; ``cfg`` the ModelConfig)."""
    p = cfg.powerbev
    lower = (p.x_bound[0], p.y_bound[0])
    cell = (p.x_bound[2], p.y_bound[2])
    return [lift_frame(instances[s], lidar_from_ego, grid, p.lift_voxel, tuple(p.lift_heights), lower, flow[s], cell)
            for s in range(1, instances.shape[0])]


def model_grid_lookup(cfg, ego_from_lidar: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """For each voxel of the model grid (``X' x Y' x Z'``, LiDAR frame): the flat BEV cell under its
    centre and whether the centre lies in the BEV range and the lifting's height band
    [low, high) x lift_voxel metres above the ego origin."""
    p = cfg.powerbev
    grid = cfg.voxel_grid()
    index = np.stack(np.meshgrid(*[np.arange(n) for n in grid.shape], indexing="ij"), -1).reshape(-1, 3)
    ego = geometry.transform_points(ego_from_lidar, grid.index_to_centre(index))
    cells = [np.floor((ego[:, i] - b[0]) / b[2]).astype(np.int64) for i, b in enumerate((p.x_bound, p.y_bound))]
    nx, ny = (int(round((b[1] - b[0]) / b[2])) for b in (p.x_bound, p.y_bound))
    low, high = (h * p.lift_voxel for h in p.lift_heights)
    inside = (cells[0] >= 0) & (cells[0] < nx) & (cells[1] >= 0) & (cells[1] < ny)
    inside &= (ego[:, 2] >= low) & (ego[:, 2] < high)
    flat = np.where(inside, cells[0] * ny + cells[1], 0)
    # as_tensor, not from_numpy: it follows a device context (the meta device of profile's count)
    return torch.as_tensor(flat.reshape(grid.shape)), torch.as_tensor(inside.reshape(grid.shape))


def model_grid_forecast(segmentation: torch.Tensor, flow: torch.Tensor, flat: torch.Tensor, inside: torch.Tensor,
                        lidar_from_ego: torch.Tensor, cfg) -> tuple[torch.Tensor, torch.Tensor]:
    """BEV logits / flow ``B x S x 2 x X x Y`` (t = -1..Nf) -> the contract's ``occupancy_logits``
    ``B x (Nf+1) x C x X' x Y' x Z'`` and ``flow`` ``B x (Nf+1) x 3 x X' x Y' x Z'`` (model voxels)
    for the engine's validation: a voxel in ``inside`` takes its BEV cell's GMO-vs-background
    margin (free logit 0), any other voxel a margin that never wins; flow in the LiDAR frame, z 0.
    PowerBEV-3D's forecasts themselves are ``lift_forecast``'s (full grid, instances)."""
    segmentation, flow = segmentation[:, 1:], flow[:, 1:]
    margin = (segmentation[:, :, 1] - segmentation[:, :, 0]).flatten(2)[..., flat]  # B x T x X' x Y' x Z'
    gmo = torch.where(inside, margin, -margin.abs() - 1.0)
    logits = [torch.zeros_like(gmo), gmo] + [-margin.abs() - 1.0] * (cfg.num_classes - 2)
    p = cfg.powerbev
    planar = torch.stack([flow[:, :, 1] * p.x_bound[2], flow[:, :, 0] * p.y_bound[2]], 2)  # ego metres
    planar = torch.cat([planar, torch.zeros_like(planar[:, :, :1])], 2).flatten(3)[..., flat]
    vectors = torch.einsum("ij,btj...->bti...", lidar_from_ego[:3, :3].to(planar), planar) / cfg.voxel_grid().voxel_size
    return torch.stack(logits, 2), vectors
