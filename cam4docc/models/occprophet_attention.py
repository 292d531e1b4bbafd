"""OccProphet's attention parts (ICLR 2025, github JLChen-C/OccProphet, ``necks/unet_trans.py`` and
``necks/attention.py``), in plain torch: the causal ``TemporalAttention`` over frames, Swin's
``WindowAttention`` (relative position bias, no shift) and ``HybridFusion``, which rebuilds a voxel
volume from a scene vector, a BEV plane and a height profile, each attended over time.

Residual conventions follow mmcv's ``MultiheadAttention`` and ``FFN``, which add their input to their
output: the blocks below call them on normalised inputs and add the result to the un-normalised
stream, so the stream receives the normalised input as well (``x + (norm(x) + f(norm(x)))``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ConvNormReLU(nn.Module):
    """mmcv's ``ConvModule``: ``nn.Conv{dims}d`` (no bias) + BatchNorm + ReLU; ``norm`` replaces
    the BatchNorm (e.g. an ``InstanceNorm3d``). ``B x C x ...`` -> ``B x out x ...``."""

    def __init__(self, dims: int, in_channels: int, out_channels: int, kernel: int = 1, stride: int = 1,
                 norm: nn.Module | None = None):
        super().__init__()
        conv = {1: nn.Conv1d, 3: nn.Conv3d}[dims]
        batch_norm = {1: nn.BatchNorm1d, 3: nn.BatchNorm3d}[dims]
        self.conv = conv(in_channels, out_channels, kernel, stride=stride, padding=(kernel - 1) // 2, bias=False)
        nn.init.kaiming_normal_(self.conv.weight, mode="fan_out", nonlinearity="relu")
        self.bn = norm if norm is not None else batch_norm(out_channels)
        self.activate = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.activate(self.bn(self.conv(x)))


class FeedForward(nn.Module):
    """mmcv's ``FFN`` with its identity: ``x + Linear(ReLU(Linear(x)))``, 4 x hidden channels.
    ``... x C`` -> ``... x C``."""

    def __init__(self, channels: int):
        super().__init__()
        self.layers = nn.Sequential(nn.Sequential(nn.Linear(channels, 4 * channels), nn.ReLU(inplace=True)),
                                    nn.Linear(4 * channels, channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.layers(x)


class ResidualMultiheadAttention(nn.Module):
    """mmcv's ``MultiheadAttention`` (batch first) with its identity: ``query + attention(query,
    key, value)``. ``B x L x C`` -> ``B x L x C``; ``mask`` ``L x L`` bool, True = not attended."""

    def __init__(self, channels: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(channels, heads, batch_first=True)

    def forward(self, query, key, value, mask=None):
        return query + self.attn(query, key, value, attn_mask=mask, need_weights=False)[0]


def causal_mask(frames: int, device=None) -> torch.Tensor:
    """``frames x frames`` bool, True where frame i would attend a later frame j > i (masked)."""
    return torch.ones(frames, frames, dtype=torch.bool, device=device).tril().logical_not()


class TemporalAttention(nn.Module):
    """Self-attention over frames at each location: ``B x T x C`` or ``B x T x N x C`` (N locations)
    -> the same shape. A learned per-frame embedding is added, then pre-norm attention (masked to
    earlier frames by ``mask``), a pre-norm feed-forward and a final LayerNorm."""

    def __init__(self, channels: int, heads: int, frames: int):
        super().__init__()
        self.temporal_pe = nn.Parameter(torch.randn(frames, channels))
        self.pre_norm = nn.LayerNorm(channels)
        self.attn = ResidualMultiheadAttention(channels, heads)
        self.post_norm = nn.LayerNorm(channels)
        self.ffn = FeedForward(channels)
        self.out_norm = nn.LayerNorm(channels)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        per_location = x.dim() == 4
        if per_location:
            b, t, n, c = x.shape
            x = x.transpose(1, 2).flatten(0, 1)  # B N x T x C
        x = x + self.temporal_pe[None]
        normed = self.pre_norm(x)
        x = x + self.attn(normed, normed, normed, mask)
        x = x + self.ffn(self.post_norm(x))
        x = self.out_norm(x)
        if per_location:
            x = x.view(b, n, t, c).transpose(1, 2).contiguous()
        return x


def relative_position_index(window: int) -> torch.Tensor:
    """Swin's ``window^2 x window^2`` index into the ``(2 window - 1)^2`` relative-offset table:
    (dy + window - 1) (2 window - 1) + (dx + window - 1) for cells i, j, d = cell i - cell j."""
    rows, cols = torch.meshgrid(torch.arange(window), torch.arange(window), indexing="ij")
    rows, cols = rows.flatten(), cols.flatten()
    dy = rows[:, None] - rows[None, :] + window - 1
    dx = cols[:, None] - cols[None, :] + window - 1
    return dy * (2 * window - 1) + dx


class WindowAttention(nn.Module):
    """Multi-head self-attention within non-overlapping ``window x window`` windows of a plane
    (Swin's W-MSA, no shift), with a learned relative-position bias per head. The plane is
    zero-padded at its right / bottom to whole windows (the padding cells take part as keys, as in
    the original's ``pad_small_map``) and cropped back. ``B x (H W) x C`` -> the same."""

    def __init__(self, channels: int, heads: int, window: int):
        super().__init__()
        self.window, self.heads = window, heads
        self.scale = (channels // heads) ** -0.5
        self.relative_position_bias_table = nn.Parameter(torch.zeros((2 * window - 1) ** 2, heads))
        nn.init.trunc_normal_(self.relative_position_bias_table, std=0.02)
        # persistent, as the original's (its checkpoints hold it)
        self.register_buffer("relative_position_index", relative_position_index(window))
        self.qkv = nn.Linear(channels, 3 * channels)
        self.proj = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor, height: int, width: int) -> torch.Tensor:
        b, _, c = x.shape
        w = self.window
        plane = F.pad(x.view(b, height, width, c), (0, 0, 0, (-width) % w, 0, (-height) % w))
        hp, wp = plane.shape[1:3]
        windows = plane.view(b, hp // w, w, wp // w, w, c).permute(0, 1, 3, 2, 4, 5).reshape(-1, w * w, c)
        q, k, v = self.qkv(windows).view(len(windows), w * w, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        bias = self.relative_position_bias_table[self.relative_position_index.view(-1)].view(w * w, w * w, -1)
        attention = (q * self.scale) @ k.transpose(-2, -1) + bias.permute(2, 0, 1)[None]
        out = self.proj((attention.softmax(dim=-1) @ v).transpose(1, 2).reshape(len(windows), w * w, c))
        out = out.view(b, hp // w, wp // w, w, w, c).permute(0, 1, 3, 2, 4, 5).reshape(b, hp, wp, c)
        return out[:, :height, :width].reshape(b, height * width, c)


class HybridFusion(nn.Module):
    """OccProphet's HybridFusion: voxels ``B x T x C x X x Y x Z`` -> ``B x T x C x X x Y x Z``
    rebuilt from three views of them, each attended over time (causally):
    - scene: the volume's mean -> 1 x 1 x 1 conv + BatchNorm + ReLU -> a ``C`` vector per frame;
    - BEV: the mean over z -> window attention and a feed-forward (pre-norm) -> per cell;
    - height: the mean over x, y -> a conv along z + BatchNorm + ReLU -> per z.
    Output = BEV + scene (broadcast over cells) + height (broadcast over x, y), plus the input
    with ``residual``; with ``residual`` off (its configs) the input reaches the output only
    through these three summaries."""

    def __init__(self, channels: int, heads: int, window: int, frames: int, height_kernel: int = 3,
                 residual: bool = False):
        super().__init__()
        self.residual = residual
        self.scene_branch = nn.Sequential(nn.AdaptiveAvgPool3d(1), ConvNormReLU(3, channels, channels))
        self.scene_temporal_attn = TemporalAttention(channels, heads, frames)
        self.bev_pre_norm = nn.LayerNorm(channels)
        self.bev_branch = WindowAttention(channels, heads, window)
        self.bev_ffn = FeedForward(channels)
        self.bev_post_norm = nn.LayerNorm(channels)
        self.bev_out_norm = nn.LayerNorm(channels)
        self.bev_temporal_attn = TemporalAttention(channels, heads, frames)
        self.height_branch = ConvNormReLU(1, channels, channels, height_kernel)
        self.height_temporal_attn = TemporalAttention(channels, heads, frames)

    def forward(self, voxels: torch.Tensor) -> torch.Tensor:
        b, t, c, nx, ny, nz = voxels.shape
        mask = causal_mask(t, voxels.device)
        scene = self.scene_temporal_attn(self.scene_branch(voxels.reshape(b * t, c, nx, ny, nz)).view(b, t, c), mask)
        bev = voxels.mean(dim=-1).permute(0, 1, 3, 4, 2).reshape(b * t, nx * ny, c)
        bev = bev + self.bev_branch(self.bev_pre_norm(bev), nx, ny)
        bev = self.bev_out_norm(bev + self.bev_ffn(self.bev_post_norm(bev)))
        bev = self.bev_temporal_attn(bev.view(b, t, nx * ny, c), mask) + scene[:, :, None]
        height = self.height_branch(voxels.mean(dim=(-3, -2)).reshape(b * t, c, nz)).view(b, t, c, nz)
        height = self.height_temporal_attn(height.transpose(-2, -1), mask).transpose(-2, -1)
        out = bev.transpose(-2, -1).reshape(b, t, c, nx, ny, 1) + height[:, :, :, None, None, :]
        return out + voxels if self.residual else out
