"""Voxel encoder: a 3D ResNet-18 (a 3 x 3 x 3 stem, four stages of two basic blocks) that turns
the motion-aware feature ``F_pm`` into four scales ``F_pm^i``."""

from __future__ import annotations

import torch
from torch import nn

from cam4docc.models.config import ModelConfig
from cam4docc.models.registry import VOXEL_ENCODERS

#: Normalisation layers of the 3D parts (``model.norm_3d``). ``batch``: BatchNorm3d, the paper's
#: (statistics over the batch while training, running averages at test). ``instance``:
#: InstanceNorm3d with affine weights: each volume's own statistics, at train and test alike. At
#: one sample per batch, BatchNorm trains on those same per-volume statistics (the per-frame heads
#: aside, where its batch is the Nf + 1 frames) but predicts with running averages that describe
#: no single volume: on the demo world that mismatch cost the tiny OCFNet 41 % of its GMO IoU_f
#: (docs/training.md, "Normalisation at small batches").
NORMS_3D = {
    "batch": lambda channels: nn.BatchNorm3d(channels),
    "instance": lambda channels: nn.InstanceNorm3d(channels, affine=True),
}


def norm_3d(kind: str, channels: int) -> nn.Module:
    """The ``kind`` normalisation (a key of ``NORMS_3D``) of ``B x channels x X x Y x Z`` volumes."""
    if kind not in NORMS_3D:
        raise ValueError(f"norm_3d: unknown {kind!r}; choose one of {sorted(NORMS_3D)}")
    return NORMS_3D[kind](channels)


def conv_norm_relu_3d(
    in_channels: int, out_channels: int, kernel=3, stride=1, relu: bool = True, norm: str = "batch"
) -> nn.Sequential:
    """Conv3d (same padding, no bias) + the ``norm`` normalisation (``NORMS_3D``) (+ ReLU)."""
    kernel = (kernel,) * 3 if isinstance(kernel, int) else tuple(kernel)
    layers = [
        nn.Conv3d(in_channels, out_channels, kernel, stride=stride, padding=tuple(k // 2 for k in kernel), bias=False),
        norm_3d(norm, out_channels),
    ]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class BasicBlock3d(nn.Module):
    """ResNet basic block in 3D: ``B x Cin x X x Y x Z`` -> ``B x Cout x X/s x Y/s x Z/s``
    (sizes rounded up), two convs of ``kernel`` with an identity or 1 x 1 x 1 projection shortcut."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, kernel=3, norm: str = "batch"):
        super().__init__()
        self.conv1 = conv_norm_relu_3d(in_channels, out_channels, kernel, stride, norm=norm)
        self.conv2 = conv_norm_relu_3d(out_channels, out_channels, kernel, relu=False, norm=norm)
        self.shortcut = (
            nn.Identity()
            if stride == 1 and in_channels == out_channels
            else conv_norm_relu_3d(in_channels, out_channels, 1, stride, relu=False, norm=norm)
        )
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.conv2(self.conv1(x)) + self.shortcut(x))


class ResNet18Encoder3d(nn.Module):
    """``B x Cin x X x Y x Z`` -> four scales ``B x C_i x X_i x Y_i x Z_i`` (C_i = ``channels[i]``,
    each stage's first block has stride ``strides[i]``). ``kernel`` 3 or e.g. (3, 3, 1) for BEV
    volumes with Z = 1 (a stride on a singleton z with kernel 1 keeps it 1). ``norm``: a key of
    ``NORMS_3D``."""

    def __init__(self, in_channels: int, channels: tuple[int, ...], strides: tuple[int, ...], kernel=3,
                 norm: str = "batch", stem_kernel=None):
        super().__init__()
        # stem_kernel 1: the reference's channel projection (default: ``kernel``)
        self.stem = conv_norm_relu_3d(in_channels, channels[0], kernel if stem_kernel is None else stem_kernel,
                                      norm=norm)
        stages, previous = [], channels[0]
        for width, stride in zip(channels, strides):
            stages.append(nn.Sequential(BasicBlock3d(previous, width, stride, kernel, norm),
                                        BasicBlock3d(width, width, 1, kernel, norm)))
            previous = width
        self.stages = nn.ModuleList(stages)
        self.out_channels = tuple(channels)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        scales = []
        for stage in self.stages:
            x = stage(x)
            scales.append(x)
        return scales


@VOXEL_ENCODERS.register("resnet18_3d")
def _resnet18_3d(cfg: ModelConfig, in_channels: int) -> nn.Module:
    channels = tuple(cfg.num_input_frames * c for c in cfg.voxel_channels_per_frame)  # (Np + 1) c_i
    return ResNet18Encoder3d(in_channels, channels, tuple(cfg.voxel_encoder_strides), norm=cfg.norm_3d,
                             stem_kernel=cfg.voxel_stem_kernel)
