"""Voxel decoder (a 3D FPN: top-down, each scale concatenated with the upsampled coarser one) and
the heads: occupancy (class logits; softmax in the loss and argmax at prediction) and flow
(a 1 x 1 x 1 conv to 3 channels)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cam4docc.models.config import ModelConfig
from cam4docc.models.registry import DECODERS
from cam4docc.models.voxel_encoder import conv_norm_relu_3d


class FPNDecoder3d(nn.Module):
    """Scales ``B x b_i x X_i x Y_i x Z_i`` (finest first) -> ``B x out_channels x X_0 x Y_0 x Z_0``:
    the coarsest is projected 1 x 1 x 1, then each finer scale is concatenated with the trilinear
    upsampled result and fused by a conv of ``kernel`` (3 x 3 x 3, or (3, 3, 1) for BEV volumes).
    ``norm``: a key of ``NORMS_3D``."""

    def __init__(self, in_channels: tuple[int, ...], out_channels: int, kernel=3, norm: str = "batch"):
        super().__init__()
        self.lateral = conv_norm_relu_3d(in_channels[-1], out_channels, 1, norm=norm)
        self.fuse = nn.ModuleList(
            [conv_norm_relu_3d(c + out_channels, out_channels, kernel, norm=norm) for c in in_channels[:-1]]
        )
        self.out_channels = out_channels

    def forward(self, scales: list[torch.Tensor]) -> torch.Tensor:
        x = self.lateral(scales[-1])
        for fuse, skip in zip(reversed(self.fuse), reversed(scales[:-1])):
            x = F.interpolate(x, size=skip.shape[2:], mode="trilinear", align_corners=False)
            x = fuse(torch.cat([skip, x], dim=1))
        return x


@DECODERS.register("fpn_3d")
def _fpn_3d(cfg: ModelConfig, in_channels: tuple[int, ...]) -> nn.Module:
    return FPNDecoder3d(tuple(in_channels), cfg.num_predicted_frames * cfg.decoder_channels_per_frame,
                        norm=cfg.norm_3d)


class FrameHead(nn.Module):
    """Per-frame head shared over time: ``B x (T c) x X x Y x Z`` -> ``B x T x out x X x Y x Z``
    (a 1 x 1 x 1 conv + the ``norm`` normalisation + ReLU, then a 1 x 1 x 1 conv to ``out_channels``)."""

    def __init__(self, frames: int, channels: int, out_channels: int, norm: str = "batch"):
        super().__init__()
        self.frames = frames
        self.hidden = conv_norm_relu_3d(channels, channels, 1, norm=norm)
        self.out = nn.Conv3d(channels, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, _, nx, ny, nz = x.shape
        x = x.reshape(batch * self.frames, -1, nx, ny, nz)
        x = self.out(self.hidden(x))
        return x.view(batch, self.frames, -1, nx, ny, nz)
