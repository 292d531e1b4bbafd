"""The voxel side of the reference's OCFNet, in plain torch: its past-feature warp (nearest-voxel
scatter, ``warp: nearest``) and pose channels (``pose_encoding: reference``), its 3D FPN
(``decoder: fpn_3d_reference``: a lateral 1 x 1 x 1 conv per scale, top-down sums, a 3 x 3 x 3
conv per scale, every scale kept) and its heads (``head: multiscale``: per-scale convs fused by
softmax weights predicted from the finest scale). What each does differently from the paper is in
``cam4docc/models/README.md`` ("Reference presets")."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cam4docc import geometry
from cam4docc.models.config import ModelConfig
from cam4docc.models.registry import DECODERS, HEADS
from cam4docc.models.voxel_encoder import conv_norm_relu_3d

#: The reference's warp scatters the kept voxels in this many chunks ("hard coding for reducing
#: memory usage"); its loop stops one short, so the last chunk (and the remainder) stays zero.
WARP_CHUNKS = 32


def reference_egomotion(present_from_lidar: torch.Tensor) -> torch.Tensor:
    """``present_from_lidar`` ``B x T_in x 4 x 4`` -> the reference's ``future_egomotion``
    ``B x (T_in - 1) x 4 x 4``: frame k+1 <- frame k (metres), computed in float64."""
    poses = present_from_lidar.double()
    return (torch.linalg.inv(poses[:, 1:]) @ poses[:, :-1]).float()


def pose_vector(matrix: torch.Tensor) -> torch.Tensor:
    """``... x 4 x 4`` -> ``... x 6``: translation, then the reference's x, y, z angles
    (``mat2pose_vec``: from the third column and the first row, radians)."""
    rot_x = torch.atan2(-matrix[..., 1, 2], matrix[..., 2, 2])
    cos_y = torch.sqrt(matrix[..., 1, 2] ** 2 + matrix[..., 2, 2] ** 2)
    rot_y = torch.atan2(matrix[..., 0, 2], cos_y)
    rot_z = torch.atan2(-matrix[..., 0, 1], matrix[..., 0, 0])
    return torch.cat([matrix[..., :3, 3], torch.stack([rot_x, rot_y, rot_z], dim=-1)], dim=-1)


def grid_scale_and_shift(grid: geometry.VoxelGrid) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Voxels per metre along x, y, z, and the voxel index of the LiDAR origin (the reference's
    ``ego_center_shift_proportion`` x size), as the reference computes them."""
    extent = [high - low for low, high in zip(grid.lower, grid.upper)]
    scale = tuple(n / e for n, e in zip(grid.shape, extent))
    shift = tuple(abs(low) / e * n for low, e, n in zip(grid.lower, extent, grid.shape))
    return scale, shift


def to_voxel_units(transform: torch.Tensor, scale: tuple[float, ...]) -> torch.Tensor:
    """A copy of ``B x 4 x 4`` with its translation in voxels (the reference does this in place)."""
    transform = transform.clone()
    for axis, s in enumerate(scale):
        transform[:, axis, 3] = transform[:, axis, 3] * s
    return transform


def scale_gradient(x: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """``x`` unchanged (bit for bit); its gradient multiplied by ``factor`` (broadcast to ``x``)."""
    return x.detach() + (x - x.detach()) * factor


def nearest_warp(volume: torch.Tensor, transform: torch.Tensor, shift: tuple[float, ...],
                 warp_last_chunk: bool = False, chunk_gradient: bool = False) -> torch.Tensor:
    """The reference's ``warp_features``: ``B x C x X x Y x Z`` -> the same, each voxel's features
    written to the voxel nearest to ``transform`` (``B x 4 x 4``, translation in voxels) applied to
    its index minus ``shift`` (voxel corners, not centres), zeros where nothing lands. The writes go
    in ``WARP_CHUNKS`` chunks of the kept voxels; the reference skips the last (``warp_last_chunk``
    False), leaving the highest-x slab of the last sample unwarped. ``chunk_gradient``: the
    gradient of each written voxel multiplied by the number of its chunk's voxels of the same
    sample, as the reference's backward gives it: its batch index is ``N x 1`` against the voxel
    indices' ``N``, so each chunk's write broadcasts to ``n x n`` (the same values, ``n`` times)
    and the backward sums the ``n`` copies (at its one sample per GPU: x the chunk size, about
    kept voxels / 32; the present frame is not warped and keeps its gradient)."""
    if volume.is_meta:  # which voxels land where depends on the values: no shapes without them (a
        return torch.zeros_like(volume)  # scatter, which the FLOP count of the meta device does not see)
    b, _, nx, ny, nz = volume.shape
    axes = [torch.arange(n, dtype=torch.float, device=volume.device) for n in (nx, ny, nz)]
    index = torch.stack([*torch.meshgrid(*axes, indexing="ij"), torch.ones(nx, ny, nz, device=volume.device)], -1)
    for axis in range(3):
        index[..., axis] = index[..., axis] - shift[axis]
    index = index.view(-1, 4).unsqueeze(-1)
    moved = (transform.unsqueeze(1) @ index).squeeze(-1).view(-1, 4)
    for axis in range(3):
        moved[:, axis] = moved[:, axis] + shift[axis]
        index[:, axis] = index[:, axis] + shift[axis]
    moved, source = moved.round().long(), index.squeeze(-1).round().long()
    batch = torch.arange(b, device=volume.device).repeat_interleave(nx * ny * nz)
    source = source.repeat(b, 1)
    kept = ((moved[:, :3] >= 0) & (moved[:, :3] < torch.tensor([nx, ny, nz], device=volume.device))).all(-1)
    moved, source, batch = moved[kept], source[kept], batch[kept]
    warped = torch.zeros_like(volume)
    gap = len(moved) // WARP_CHUNKS
    chunks = [slice(chunk * gap, (chunk + 1) * gap) for chunk in range(WARP_CHUNKS - 1)]
    if warp_last_chunk:
        chunks.append(slice((WARP_CHUNKS - 1) * gap, None))
    for s in chunks:
        values = volume[batch[s], :, source[s, 0], source[s, 1], source[s, 2]]
        if chunk_gradient:
            counts = torch.bincount(batch[s], minlength=b)[batch[s]]
            values = scale_gradient(values, counts[:, None].to(values.dtype))
        warped[batch[s], :, moved[s, 0], moved[s, 1], moved[s, 2]] = values
    return warped


def reference_warp(volumes: torch.Tensor, present_from_lidar: torch.Tensor, grid: geometry.VoxelGrid,
                   warp_last_chunk: bool = False, chunk_gradient: bool = False) -> torch.Tensor:
    """The reference's ``cumulative_warp_occ``: ``volumes`` ``B x T_in x C x X x Y x Z`` (each in its
    frame's LiDAR frame), ``present_from_lidar`` ``B x T_in x 4 x 4`` -> volumes in the present
    frame by ``nearest_warp``. As the reference composes them, the t = -2 transform is made from the
    t = -1 one already in voxels and converted again (its t = -1 part scaled twice: x 1.25^2 at
    0.8 m voxels). ``warp_last_chunk``, ``chunk_gradient``: ``nearest_warp``'s."""
    scale, shift = grid_scale_and_shift(grid)
    egomotion = reference_egomotion(present_from_lidar)
    warped = [volumes[:, -1]]
    cumulative = to_voxel_units(egomotion[:, -1], scale)
    for t in reversed(range(volumes.shape[1] - 1)):
        warped.append(nearest_warp(volumes[:, t], cumulative, shift, warp_last_chunk, chunk_gradient))
        if t > 0:
            cumulative = to_voxel_units(cumulative @ egomotion[:, t - 1], scale)
    return torch.stack(warped[::-1], dim=1)


def reference_poses(present_from_lidar: torch.Tensor, grid: geometry.VoxelGrid) -> torch.Tensor:
    """The reference's pose channels: ``present_from_lidar`` ``B x T_in x 4 x 4`` -> ``B x T_in x 6``,
    zeros at t = -Np, then ``pose_vector`` of frame t-1 in frame t. As it runs with one sample per
    GPU, its warp has by then converted the t = -1 -> 0 translation to voxels in place, so the
    present's channels carry that translation in voxels (x 1.25 at 0.8 m), the others metres."""
    scale, _ = grid_scale_and_shift(grid)
    egomotion = reference_egomotion(present_from_lidar)
    seen = torch.cat([egomotion[:, :-1], to_voxel_units(egomotion[:, -1], scale)[:, None]], dim=1)
    return torch.cat([seen.new_zeros(len(seen), 1, 6), pose_vector(seen)], dim=1)


class ReferenceFPNDecoder3d(nn.Module):
    """The reference's FPN3D: scales ``B x b_i x X_i x Y_i x Z_i`` (finest first) -> the same
    number of scales, each ``B x out_channels x X_i x Y_i x Z_i``: a 1 x 1 x 1 conv per scale,
    each coarser sum trilinearly upsampled and added top-down, then a 3 x 3 x 3 conv per scale
    (every conv + norm + ReLU)."""

    def __init__(self, in_channels: tuple[int, ...], out_channels: int, norm: str = "batch"):
        super().__init__()
        self.lateral = nn.ModuleList([conv_norm_relu_3d(c, out_channels, 1, norm=norm) for c in in_channels])
        self.output = nn.ModuleList([conv_norm_relu_3d(out_channels, out_channels, 3, norm=norm)
                                     for _ in in_channels])
        self.out_channels = out_channels

    def forward(self, scales: list[torch.Tensor]) -> list[torch.Tensor]:
        laterals = [conv(x) for conv, x in zip(self.lateral, scales)]
        for i in range(len(laterals) - 1, 0, -1):
            laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=laterals[i - 1].shape[2:],
                                                              mode="trilinear", align_corners=False)
        return [conv(x) for conv, x in zip(self.output, laterals)]


@DECODERS.register("fpn_3d_reference")
def _fpn_3d_reference(cfg: ModelConfig, in_channels: tuple[int, ...]) -> nn.Module:
    return ReferenceFPNDecoder3d(tuple(in_channels), cfg.num_predicted_frames * cfg.decoder_channels_per_frame,
                                 cfg.norm_3d)


class MultiScaleHead(nn.Module):
    """The reference's OccHead / FlowHead: scales ``B x (F c) x X_i x Y_i x Z_i`` (finest first) ->
    ``B x F x out x X_0 x Y_0 x Z_0``. Per frame: a 3 x 3 x 3 conv per scale; softmax weights over
    the scales from the finest (1 x 1 x 1 convs c -> c/2 -> scales); the weighted sum of the scales
    upsampled to the finest; a 1 x 1 x 1 conv to c/2 + norm + ReLU; a 1 x 1 x 1 conv to ``out``
    (with a zero-initialised bias only if ``out_bias``: the reference's flow head has one, its
    occupancy head none)."""

    def __init__(self, frames: int, channels: int, out_channels: int, num_scales: int, out_bias: bool,
                 norm: str = "batch"):
        super().__init__()
        self.frames = frames
        self.scale_convs = nn.ModuleList([conv_norm_relu_3d(channels, channels, 3, norm=norm)
                                          for _ in range(num_scales)])
        self.scale_weights = nn.Sequential(conv_norm_relu_3d(channels, channels // 2, 1, norm=norm),
                                           nn.Conv3d(channels // 2, num_scales, 1, bias=False))
        self.hidden = conv_norm_relu_3d(channels, channels // 2, 1, norm=norm)
        self.out = nn.Conv3d(channels // 2, out_channels, 1, bias=out_bias)
        if out_bias:
            nn.init.zeros_(self.out.bias)

    def forward(self, scales: list[torch.Tensor]) -> torch.Tensor:
        batch = scales[0].shape[0]
        features = [conv(x.reshape(batch * self.frames, -1, *x.shape[2:])) for conv, x in zip(self.scale_convs,
                                                                                                scales)]
        weights = torch.softmax(self.scale_weights(features[0]), dim=1)
        size = features[0].shape[2:]
        fused = 0
        for feature, weight in zip(features, torch.unbind(weights, dim=1)):
            fused = fused + F.interpolate(feature, size=size, mode="trilinear", align_corners=False) * weight[:, None]
        out = self.out(self.hidden(fused))
        return out.view(batch, self.frames, *out.shape[1:])


@HEADS.register("multiscale")
def _multiscale(cfg: ModelConfig, out_channels: int, role: str) -> nn.Module:
    return MultiScaleHead(cfg.num_predicted_frames, cfg.decoder_channels_per_frame, out_channels,
                          len(cfg.voxel_channels_per_frame), out_bias=role == "flow", norm=cfg.norm_3d)
