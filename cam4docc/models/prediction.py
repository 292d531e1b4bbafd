"""Prediction module: per scale, stacked residual 3D units (2 at the input width, 1 expanding,
2 at the output width; kernel 3 x 3 x 1, as PowerBEV and the reference) that expand time from
Np + 1 to Nf + 1: ``F_pm^i`` ((Np + 1) c_i channels) -> ``F_pf^i`` ((Nf + 1) c_i channels)."""

from __future__ import annotations

import torch
from torch import nn

from cam4docc.models.config import ModelConfig
from cam4docc.models.registry import PREDICTORS
from cam4docc.models.voxel_encoder import norm_3d


class ResidualUnit3d(nn.Module):
    """``B x Cin x X x Y x Z`` -> ``B x Cout x X x Y x Z``: one conv of ``kernel`` (same padding)
    + the ``norm`` normalisation + LeakyReLU, added to the input (or to its 1 x 1 x 1 projection
    when Cin != Cout)."""

    def __init__(self, in_channels: int, out_channels: int, kernel=(3, 3, 1), norm: str = "batch"):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv3d(in_channels, out_channels, kernel, padding=tuple(k // 2 for k in kernel), bias=False),
            norm_3d(norm, out_channels),
            nn.LeakyReLU(inplace=True),
        )
        self.shortcut = (
            nn.Identity()
            if in_channels == out_channels
            else nn.Sequential(nn.Conv3d(in_channels, out_channels, 1, bias=False), norm_3d(norm, out_channels))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x) + self.shortcut(x)


class ResidualPredictor(nn.Module):
    """Scales ``B x a_i x X_i x Y_i x Z_i`` -> ``B x b_i x X_i x Y_i x Z_i`` (same sizes), with
    ``a_i = in_channels[i]``, ``b_i = out_channels[i]`` and ``blocks = (n_in, n_expand, n_out)``
    residual units at widths a_i, a_i -> b_i (first of them), b_i."""

    def __init__(self, in_channels, out_channels, blocks=(2, 1, 2), kernel=(3, 3, 1), norm: str = "batch"):
        super().__init__()
        n_in, n_expand, n_out = blocks
        streams = []
        for a, b in zip(in_channels, out_channels):
            layers = [ResidualUnit3d(a, a, kernel, norm) for _ in range(n_in)]
            layers += [ResidualUnit3d(a if i == 0 else b, b, kernel, norm) for i in range(n_expand)]
            layers += [ResidualUnit3d(b, b, kernel, norm) for _ in range(n_out)]
            streams.append(nn.Sequential(*layers))
        self.scales = nn.ModuleList(streams)
        self.out_channels = tuple(out_channels)

    def forward(self, scales: list[torch.Tensor]) -> list[torch.Tensor]:
        return [module(x) for module, x in zip(self.scales, scales)]


@PREDICTORS.register("residual_3d")
def _residual_3d(cfg: ModelConfig) -> nn.Module:
    c = cfg.voxel_channels_per_frame
    return ResidualPredictor(
        [cfg.num_input_frames * ci for ci in c],
        [cfg.num_predicted_frames * ci for ci in c],
        tuple(cfg.predictor_blocks),
        tuple(cfg.predictor_kernel),
        cfg.norm_3d,
    )
