"""OccProphet's voxel side (ICLR 2025, github JLChen-C/OccProphet), in plain torch: its past-frame
warp, the 3D UNet with ``HybridFusion`` on its upsampling path, the Forecaster
(``ConditionalGenerator``: a scene-conditioned kernel maps the past frames to the future ones) and
the Observer -> Forecaster -> Refiner predictor of one stream (``UNetPredictor``).

Shapes: ``B x T x C x X x Y x Z`` (frames before channels) throughout, as the original."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cam4docc import geometry
from cam4docc.models.occprophet_attention import ConvNormReLU, HybridFusion, TemporalAttention
from cam4docc.models.reference_voxel import grid_scale_and_shift, reference_egomotion, to_voxel_units
from cam4docc.models.voxel_encoder import norm_3d

#: OccProphet's ``warp_features`` loops over the columns of its N x 4 voxel index instead of its
#: rows, so it writes 4 voxels of each past volume and leaves the rest zero (its released models
#: were trained so: the past frames reach its predictor as their pose channels only).
OCCPROPHET_WRITTEN_VOXELS = 4


def _first_kept_warp(volume: torch.Tensor, transform: torch.Tensor, shift: tuple[float, ...],
                     written: int) -> torch.Tensor:
    """``volume`` ``B x C x X x Y x Z`` -> zeros but for the first ``written`` voxels (raster order,
    sample-major) whose corner, moved by ``transform`` (``B x 4 x 4``, translation in voxels) about
    ``shift``, lands inside: each written at its nearest voxel."""
    if volume.is_meta:
        return torch.zeros_like(volume)
    b, _, nx, ny, nz = volume.shape
    axes = [torch.arange(n, dtype=torch.float, device=volume.device) for n in (nx, ny, nz)]
    index = torch.stack([*torch.meshgrid(*axes, indexing="ij"), torch.ones(nx, ny, nz, device=volume.device)], -1)
    centred = index.view(-1, 4).clone()
    for axis in range(3):
        centred[:, axis] -= shift[axis]
    moved = (transform[:, None] @ centred[None, :, :, None]).squeeze(-1)  # B x N x 4
    for axis in range(3):
        moved[..., axis] += shift[axis]
    moved = moved.round().long().view(-1, 4)
    source = index.view(-1, 4).round().long().repeat(b, 1)
    batch = torch.arange(b, device=volume.device).repeat_interleave(nx * ny * nz)
    kept = ((moved[:, :3] >= 0) & (moved[:, :3] < torch.tensor([nx, ny, nz], device=volume.device))).all(-1)
    moved, source, batch = moved[kept][:written], source[kept][:written], batch[kept][:written]
    warped = torch.zeros_like(volume)
    warped[batch, :, moved[:, 0], moved[:, 1], moved[:, 2]] = volume[batch, :, source[:, 0], source[:, 1], source[:, 2]]
    return warped


def occprophet_warp(volumes: torch.Tensor, present_from_lidar: torch.Tensor, grid: geometry.VoxelGrid,
                    written: int = OCCPROPHET_WRITTEN_VOXELS) -> torch.Tensor:
    """OccProphet's ``cumulative_warp_occ`` (``warp: occprophet``): ``volumes`` ``B x T_in x C x X x
    Y x Z``, ``present_from_lidar`` ``B x T_in x 4 x 4`` -> the present volume unchanged and each
    past one reduced to ``written`` voxels (``OCCPROPHET_WRITTEN_VOXELS``) moved as the reference's
    nearest-voxel warp moves them (its transforms composed as the reference composes them). The
    past volumes are warped in float32 and cast back, as its warp does (in a model run in float64
    too: their gradient then passes float32's rounding, as theirs)."""
    scale, shift = grid_scale_and_shift(grid)
    egomotion = reference_egomotion(present_from_lidar)
    warped = [volumes[:, -1]]
    cumulative = to_voxel_units(egomotion[:, -1], scale)
    for t in reversed(range(volumes.shape[1] - 1)):
        warped.append(_first_kept_warp(volumes[:, t].float(), cumulative, shift, written).to(volumes.dtype))
        if t > 0:
            cumulative = to_voxel_units(cumulative @ egomotion[:, t - 1], scale)
    return torch.stack(warped[::-1], dim=1)


def padded_size(value: int, divisor: int) -> int:
    """``value`` up to the next multiple of ``divisor``. OccProphet pads with mmdet's
    ``make_divisible``, which rounds to the *nearest* multiple: the same wherever that is >= value,
    while below it (50 -> 48) its UNet crops the volume and its output reshape fails."""
    return -(-value // divisor) * divisor


def heads_for(channels: int, channels_per_head: int) -> int:
    return max(1, channels // channels_per_head)


class OccProphetUNet(nn.Module):
    """A 3D UNet over each frame, with ``HybridFusion`` (attention across the ``frames``) before each
    upsampling: ``B x T x C_in x X x Y x Z`` -> ``B x T x C x X x Y x Z``, C = ``channels``. The
    volume is zero-padded to a multiple of 2^``levels`` (``padded_size`` per axis), an
    optional input projection (conv + norm + ReLU, ``in_kernel``) brings it to C, ``levels`` strided
    convs double the channels and halve the grid; each way up: HybridFusion, trilinear x 2, a
    3 x 3 x 3 conv halving the channels, plus the skip; then the padding is cropped."""

    def __init__(self, in_channels: int, channels: int, frames: int, levels: int, window: int, channels_per_head: int,
                 in_kernel: int = 1, height_kernel: int = 3, residual: bool = False, norm: str = "batch"):
        super().__init__()
        self.levels = levels
        self.in_proj = (ConvNormReLU(3, in_channels, channels, in_kernel, norm=norm_3d(norm, channels))
                        if in_channels != channels else None)
        widths = [channels * 2 ** i for i in range(levels + 1)]
        self.downsample_layers = nn.ModuleList(
            ConvNormReLU(3, widths[i], widths[i + 1], 3, stride=2, norm=norm_3d(norm, widths[i + 1]))
            for i in range(levels))
        self.upsample_plugin_layers = nn.ModuleList(
            HybridFusion(widths[i], heads_for(widths[i], channels_per_head), window, frames, height_kernel, residual)
            for i in range(levels, 0, -1))
        self.upsample_layers = nn.ModuleList(
            nn.Sequential(nn.Upsample(scale_factor=2, mode="trilinear", align_corners=False),
                          ConvNormReLU(3, widths[i], widths[i - 1], 3, norm=norm_3d(norm, widths[i - 1])))
            for i in range(levels, 0, -1))

    def pad(self, x: torch.Tensor) -> torch.Tensor:
        divisor = 2 ** self.levels
        sizes = x.shape[2:]
        if all(n % divisor == 0 for n in sizes):
            return x
        nx, ny, nz = (padded_size(n, divisor) - n for n in sizes)
        return F.pad(x, (0, nz, 0, ny, 0, nx))

    def forward(self, voxels: torch.Tensor) -> torch.Tensor:
        b, t, _, nx, ny, nz = voxels.shape
        x = self.pad(voxels.flatten(0, 1))
        if self.in_proj is not None:
            x = self.in_proj(x)
        skips = [x]
        for i, down in enumerate(self.downsample_layers):
            x = down(x)
            if i < self.levels - 1:
                skips.append(x)
        for fusion, up, skip in zip(self.upsample_plugin_layers, self.upsample_layers, reversed(skips)):
            x = fusion(x.view(b, t, *x.shape[1:])).flatten(0, 1)
            x = up(x) + skip
        x = x[:, :, :nx, :ny, :nz]
        return x.reshape(b, t, -1, nx, ny, nz)


class ConditionalGenerator(nn.Module):
    """OccProphet's Forecaster: past frames ``B x T x C x X x Y x Z`` -> future frames
    ``B x T2 x C x X x Y x Z``. A scene vector per frame (global mean -> 1 x 1 x 1 conv + BatchNorm +
    ReLU), concatenated over frames, is mapped by a linear layer to a ``kernel``^3 convolution from
    the T C past channels to the T2 C future ones, applied to that sample's volume (a kernel per
    sample: the forecast is conditioned on the scene), then BatchNorm + ReLU over the T2 C channels.
    ``unused_attention`` builds the temporal attention its configs build and never run."""

    def __init__(self, in_frames: int, out_frames: int, channels: int, heads: int, kernel: int = 1,
                 unused_attention: bool = True):
        super().__init__()
        self.out_frames, self.kernel = out_frames, kernel
        self.scene_extractor = nn.Sequential(nn.AdaptiveAvgPool3d(1), ConvNormReLU(3, channels, channels))
        if unused_attention:
            self.scene_temporal_attn = TemporalAttention(channels, heads, in_frames)
        self.pred_kernel = nn.Linear(in_frames * channels, out_frames * channels * in_frames * channels * kernel ** 3)
        self.norm = nn.BatchNorm3d(out_frames * channels)
        self.act = nn.ReLU(inplace=True)

    def forward(self, voxels: torch.Tensor) -> torch.Tensor:
        b, t, c, nx, ny, nz = voxels.shape
        k = self.kernel
        scene = self.scene_extractor(voxels.reshape(b * t, c, nx, ny, nz)).view(b, t * c)
        kernels = self.pred_kernel(scene).view(b * self.out_frames * c, t * c, k, k, k)
        future = F.conv3d(voxels.reshape(1, b * t * c, nx, ny, nz), kernels, padding=(k - 1) // 2, groups=b)
        future = self.act(self.norm(future.view(b, self.out_frames * c, nx, ny, nz)))
        return future.view(b, self.out_frames, c, nx, ny, nz)


class OccProphetPredictor(nn.Module):
    """One stream (occupancy or flow) of OccProphet: voxels ``B x T_in x (c + 6) x X x Y x Z`` ->
    future features ``B x F x C x X x Y x Z`` (F = predicted frames). Observer: a UNet over the
    T_in frames; Forecaster: ``ConditionalGenerator`` to F frames; Refiner: a UNet over the
    T_in + F frames, of which the last F are kept."""

    def __init__(self, in_channels: int, in_frames: int, out_frames: int, channels: int, levels: int, window: int,
                 channels_per_head: int, observer_kernel: int, height_kernel: int, residual: bool,
                 generator_kernel: int, unused_attention: bool, norm: str = "batch"):
        super().__init__()
        self.in_frames = in_frames
        shared = dict(levels=levels, window=window, channels_per_head=channels_per_head, height_kernel=height_kernel,
                      residual=residual, norm=norm)
        self.observer = OccProphetUNet(in_channels, channels, in_frames, in_kernel=observer_kernel, **shared)
        self.forecaster = ConditionalGenerator(in_frames, out_frames, channels, heads_for(channels, channels_per_head),
                                               generator_kernel, unused_attention)
        self.refiner = OccProphetUNet(channels, channels, in_frames + out_frames, **shared)

    def forward(self, voxels: torch.Tensor) -> torch.Tensor:
        observed = self.observer(voxels)
        forecast = self.forecaster(observed)
        return self.refiner(torch.cat([observed, forecast], dim=1))[:, self.in_frames:]
