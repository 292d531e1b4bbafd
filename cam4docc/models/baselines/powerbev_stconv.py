"""PowerBEV's temporal model (its "multi-branch spatio-temporal convolution",
``powerbev/models/stconv.py``, ``layers/spatial_temporal.py``) and its ego-motion warp of past BEV
features (FIERY's ``cumulative_warp_features``), written for our package.

Time is folded into channels (``B x T x C x H x W`` -> ``B x TC x H x W``, frame-major). Per
branch (segmentation, flow): an encoder of 5 stages of 3 residual blocks (the last strided),
channels ``T_in x f_i`` for f = (16, 24, 32, 48, 64); per scale a predictor of 5 residual blocks
taking T_in = Np + 1 frames to T_out = Nf + 2 (t = -1..Nf); a decoder from the coarsest scale
(doubled by repetition) up, each stage concatenating the next finer scale (bilinearly resized,
corners aligned, when the sizes differ) and upsampling x2 by a transposed conv, to T_out x 16
channels at the input resolution; a head of 4 residual blocks (16 -> 8 -> 8 -> 4 -> 4) and a
3 x 3 conv per frame. A residual block is one 3 x 3 conv + BN + LeakyReLU (0.01) plus the identity,
or where the channels or the size change a (max-pooled / bilinearly upsampled) 1 x 1 conv + BN.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

from cam4docc.models.reference_voxel import pose_vector


class ResidualBlock(nn.Module):
    """``B x C_in x H x W`` -> ``B x C_out x H' x W'`` (H' = ceil(H / 2) when ``downsample``,
    2 H when ``upsample``)."""

    def __init__(self, in_channels: int, out_channels: int | None = None, upsample: bool = False,
                 downsample: bool = False):
        super().__init__()
        out_channels = out_channels or in_channels
        self.downsample = downsample
        if upsample:
            conv = nn.ConvTranspose2d(in_channels, out_channels, 3, stride=2, padding=1, output_padding=1, bias=False)
        else:
            conv = nn.Conv2d(in_channels, out_channels, 3, stride=2 if downsample else 1, padding=1, bias=False)
        self.body = nn.Sequential(OrderedDict(conv=conv, norm=nn.BatchNorm2d(out_channels),
                                              act=nn.LeakyReLU(inplace=True)))
        self.skip = None
        if out_channels != in_channels or upsample or downsample:
            skip = OrderedDict()
            if upsample:
                skip["resample"] = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)
            elif downsample:
                skip["resample"] = nn.MaxPool2d(kernel_size=2, stride=2)
            skip["conv"] = nn.Conv2d(in_channels, out_channels, 1, bias=False)
            skip["norm"] = nn.BatchNorm2d(out_channels)
            self.skip = nn.Sequential(skip)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        residual = self.body(x)
        if self.skip is None:
            return residual + x
        if self.downsample:  # odd sizes padded (right, bottom) so that pooling meets the strided conv
            x = F.pad(x, (0, x.shape[-1] % 2, 0, x.shape[-2] % 2), value=0)
        return residual + self.skip(x)


class SpatioTemporalBranch(nn.Module):
    """Motion-aware BEV features ``B x T_in x C_in x H x W`` -> ``B x T_out x latent x H x W``."""

    def __init__(self, in_channels: int, features: tuple[int, ...], blocks: int, frames_in: int, frames_out: int,
                 latent: int):
        super().__init__()
        widths = [in_channels, *features]
        self.encoder = nn.ModuleList(
            nn.Sequential(*[ResidualBlock((widths[i - 1] if j == 0 else widths[i]) * frames_in, widths[i] * frames_in,
                                          downsample=j == blocks - 1) for j in range(blocks)])
            for i in range(1, len(widths)))
        self.predictor = nn.ModuleList(
            nn.Sequential(ResidualBlock(f * frames_in), ResidualBlock(f * frames_in),
                          ResidualBlock(f * frames_in, f * frames_out), ResidualBlock(f * frames_out),
                          ResidualBlock(f * frames_out))
            for f in features)
        widths = [*features[::-1], latent]
        self.decoder = nn.ModuleList(
            nn.Sequential(*[ResidualBlock(widths[i - 1] * 2 * frames_out if j == 0 else widths[i] * frames_out,
                                          widths[i] * frames_out, upsample=j == 0) for j in range(blocks)])
            for i in range(1, len(widths)))
        self.frames_out = frames_out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        x = x.flatten(1, 2)
        scales = []
        for stage in self.encoder:
            x = stage(x)
            scales.append(x)
        scales = [predict(s) for predict, s in zip(self.predictor, scales)]  # B x T_out f_i x H_i x W_i
        y = None
        for i, stage in enumerate(self.decoder):
            skip = scales[-1 - i]
            if y is None:
                y = skip.repeat(1, 2, 1, 1)
            else:
                if y.shape != skip.shape:
                    y = F.interpolate(y, size=skip.shape[2:], mode="bilinear", align_corners=True)
                y = torch.cat((y, skip), dim=1)
            y = stage(y)
        return y.view(b, self.frames_out, -1, *y.shape[2:])


class BEVHead(nn.Module):
    """``B x T x C x H x W`` -> ``B x T x out x H x W``: 4 residual blocks and a 3 x 3 conv per frame."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        half, quarter = in_channels // 2, in_channels // 4
        self.blocks = nn.Sequential(ResidualBlock(in_channels, half), ResidualBlock(half),
                                    ResidualBlock(half, quarter), ResidualBlock(quarter))
        self.out = nn.Conv2d(quarter, out_channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.out(self.blocks(x.flatten(0, 1)))
        return y.view(*x.shape[:2], *y.shape[1:])


# --------------------------------------------------------------------------- ego-motion warp
def pose_matrix(vector: torch.Tensor) -> torch.Tensor:
    """``... x 6`` (tx, ty, tz, rx, ry, rz; R = Rx Ry Rz, FIERY's ``pose_vec2mat``, the inverse of
    ``reference_voxel.pose_vector``) -> ``... x 4 x 4``."""
    x, y, z = vector[..., 3], vector[..., 4], vector[..., 5]
    one, zero = torch.ones_like(x), torch.zeros_like(x)

    def matrix(*rows):
        return torch.stack(rows, -1).view(*x.shape, 3, 3)

    rz = matrix(torch.cos(z), -torch.sin(z), zero, torch.sin(z), torch.cos(z), zero, zero, zero, one)
    ry = matrix(torch.cos(y), zero, torch.sin(y), zero, one, zero, -torch.sin(y), zero, torch.cos(y))
    rx = matrix(one, zero, zero, zero, torch.cos(x), -torch.sin(x), zero, torch.sin(x), torch.cos(x))
    top = torch.cat([rx @ ry @ rz, vector[..., :3, None]], -1)
    return F.pad(top, [0, 0, 0, 1]) + F.pad(one[..., None, None], [3, 0, 3, 0])


def warp_bev(features: torch.Tensor, pose: torch.Tensor, extent: tuple[float, float]) -> torch.Tensor:
    """BEV ``B x C x X x Y`` moved by the planar part (x, y, yaw) of ``pose`` ``B x 6`` (metres,
    radians; the frame the features are in, seen from the target frame) into the target frame:
    one bilinear ``grid_sample`` (zeros outside, corners not aligned). ``extent``: half the grid's
    size in x, y (metres)."""
    angle = pose[:, 5]
    tx, ty = -pose[:, 0] / extent[0], pose[:, 1] / extent[1]  # the forward axis is the rows, inverted
    cos, sin = torch.cos(angle), torch.sin(angle)
    theta = torch.stack([cos, -sin, ty, sin, cos, tx], dim=-1).view(-1, 2, 3)
    grid = F.affine_grid(theta, size=list(features.shape), align_corners=False)
    return F.grid_sample(features, grid.float(), mode="bilinear", padding_mode="zeros", align_corners=False)


def warp_to_present_bev(features: torch.Tensor, egomotion: torch.Tensor, extent: tuple[float, float]) -> torch.Tensor:
    """``B x T x C x X x Y`` (frames t = -Np..0) -> every frame in the present's BEV frame.
    ``egomotion`` ``B x T x 6``: entry k is frame k seen from frame k + 1 (FIERY's
    ``future_egomotion``; the present's entry is not read). Frame k's motion is the product of
    entries k..T-2, converted to a pose vector and back as FIERY does."""
    frames = features.shape[1]
    if frames == 1:
        return features
    matrices = pose_matrix(egomotion)
    out = [features[:, -1]]
    accumulated = matrices[:, -2]
    for t in reversed(range(frames - 1)):
        out.append(warp_bev(features[:, t], pose_vector(accumulated), extent))
        accumulated = matrices[:, t - 1] @ accumulated
    return torch.stack(out[::-1], 1)
