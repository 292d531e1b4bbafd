"""Warp of past voxel features into the present frame: one differentiable trilinear resampling of
the whole volume (torch grid_sample) with the chained ego poses. (The reference's warp had an
index bug, and its chunked fix skipped the last slab of voxels.)"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from cam4docc import geometry


def voxel_centres(grid: geometry.VoxelGrid, device=None, dtype=torch.float32) -> torch.Tensor:
    """Centres of all voxels ``X x Y x Z x 3`` (metres, the grid's frame)."""
    axes = [
        lower + (torch.arange(n, device=device, dtype=dtype) + 0.5) * grid.voxel_size
        for lower, n in zip(grid.lower, grid.shape)
    ]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


def warp_to_present(volumes: torch.Tensor, present_from_frame: torch.Tensor, grid: geometry.VoxelGrid) -> torch.Tensor:
    """Resample volumes given on ``grid`` in their own frames into the present frame.

    ``volumes`` ``B x C x X x Y x Z`` (each in its frame t), ``present_from_frame`` ``B x 4 x 4``
    (metres; present <- frame t) -> ``B x C x X x Y x Z`` on the same grid in the present frame:
    out[p] = volume(frame_from_present @ centre(p)), trilinear, zeros outside the source volume."""
    batch = volumes.shape[0]
    nx, ny, nz = grid.shape
    if tuple(volumes.shape[2:]) != (nx, ny, nz) or tuple(present_from_frame.shape) != (batch, 4, 4):
        raise ValueError(
            f"warp_to_present: volumes {tuple(volumes.shape)} / poses {tuple(present_from_frame.shape)} "
            f"do not fit grid {grid.shape} with batch {batch}"
        )
    centres = voxel_centres(grid, volumes.device, present_from_frame.dtype).view(1, -1, 3)
    frame_from_present = geometry.torch_invert_transform(present_from_frame)
    source = geometry.torch_transform_points(frame_from_present, centres)
    # align_corners=False: -1 and +1 are the outer faces of the first and last voxels.
    normalised = 2.0 * geometry.torch_voxel_coordinates(grid, source) / source.new_tensor([nx, ny, nz]) - 1.0
    # grid_sample reads a 5-D input as (D, H, W) = (X, Y, Z) and wants coordinates as (W, H, D).
    sample_grid = normalised.flip(-1).view(batch, nx, ny, nz, 3).to(volumes.dtype)
    return F.grid_sample(volumes, sample_grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def grid_sample_flops(volume_shape: tuple[int, ...]) -> int:
    """Analytic FLOPs of one trilinear ``warp_to_present`` of a ``B x C x X x Y x Z`` volume
    (torch's FLOP counter skips grid_sample): 8 corner weights x (1 multiply + 1 add) per output
    voxel and channel."""
    batch, channels, nx, ny, nz = volume_shape
    return 16 * batch * channels * nx * ny * nz
