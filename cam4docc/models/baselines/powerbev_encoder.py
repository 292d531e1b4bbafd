"""PowerBEV's image encoder and its Lift-Splat projection to the BEV plane (github
EdwardLeeLPZ/PowerBEV, ``powerbev/models/encoder.py`` and ``powerbev.py``), written for our package.

Trunk: torchvision's ``efficientnet_b4`` (or ``_b0``) with the parameter layout of
``efficientnet-pytorch``'s (every tensor has its counterpart of the same shape;
``powerbev_keys`` renames them) and that package's computation, which differs from torchvision's
in three ways that change the numbers: TensorFlow's static "same" padding computed for the
network's nominal image size (380 px for B4, 224 for B0: a stride-2 3 x 3 conv pads 0 before and
1 after instead of 1 and 1), BatchNorm eps 1e-3 (torchvision: 1e-5), and drop-connect rates
0.2 k / K over the K blocks PowerBEV keeps (torchvision: over all blocks). We set all three on
torchvision's modules, so a PowerBEV checkpoint gives PowerBEV's features.

Only the blocks up to the stride-16 stage are kept (B4: 22 of 32, B0: 11 of 16), as PowerBEV's
``downsample: 8``: the stride-16 features (B4: 160 channels) are bilinearly upsampled (x2),
concatenated after the stride-8 ones (56) and fused by two 3 x 3 conv + BN + ReLU to 128
channels; a 1 x 1 conv gives D depth logits and C context channels, and their outer product
(softmaxed depth x context) is lifted.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from cam4docc.models.image_encoder import imagenet_state_dict, load_trunk_state
from cam4docc.models.weights_file import load_weights_file

#: trunk name -> (torchvision constructor, nominal image size, stride-8 and stride-16 channels)
TRUNKS = {
    "efficientnet_b4": (torchvision.models.efficientnet_b4, 380, 56, 160),
    "efficientnet_b0": (torchvision.models.efficientnet_b0, 224, 40, 112),
}
#: torchvision ``features`` kept: the stem and stages 1..5 (the last one at stride 16).
KEPT_FEATURES = 6
FUSED_CHANNELS = 128  # PowerBEV's upsampling_out_channels at downsample 8
DROP_CONNECT_RATE = 0.2  # efficientnet-pytorch's default
BN_EPS = 1e-3


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TensorFlow's "same" padding (before, after) of one axis of ``size`` pixels."""
    total = max((math.ceil(size / stride) - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def _pad_input(pads: tuple[int, int, int, int], module: nn.Module, args: tuple) -> tuple:
    return (F.pad(args[0], pads),)


def use_static_same_padding(conv: nn.Conv2d, size: int) -> int:
    """Make ``conv`` pad its input as efficientnet-pytorch's ``Conv2dStaticSamePadding`` built for
    a nominal input of ``size`` pixels (a forward pre-hook; the state dict is unchanged). Returns
    the nominal output size."""
    (kh, kw), (sh, sw) = conv.kernel_size, conv.stride
    top, bottom = same_padding(size, kh, sh)
    left, right = same_padding(size, kw, sw)
    conv.padding = (0, 0)
    conv.register_forward_pre_hook(functools.partial(_pad_input, (left, right, top, bottom)))
    return math.ceil(size / sh)


class EfficientNetTrunk(nn.Module):
    """Images ``B x 3 x H x W`` (ImageNet-normalised) -> (stride-8 ``B x c8 x H/8 x W/8``,
    stride-16 ``B x c16 x H/16 x W/16``) features of an EfficientNet cut after its stride-16
    stage, computed as efficientnet-pytorch computes them (module docstring)."""

    def __init__(self, name: str, pretrained_path: str | None = None, pretrained: str | None = None):
        super().__init__()
        constructor, size, self.stride8_channels, self.stride16_channels = TRUNKS[name]
        net = constructor(weights=None)
        if pretrained_path:  # a local torchvision state dict wins: nothing is downloaded
            state = load_weights_file(pretrained_path, "pretrained_path")
            load_trunk_state(net, state, f"pretrained_path {pretrained_path}")
        elif pretrained == "imagenet":
            load_trunk_state(net, imagenet_state_dict(name), "model.pretrained=imagenet")
        self.features = net.features[:KEPT_FEATURES]
        for module in self.features.modules():
            if isinstance(module, nn.BatchNorm2d):
                module.eps = BN_EPS
        size = use_static_same_padding(self.features[0][0], size)
        blocks = [block for stage in self.features[1:] for block in stage]
        for index, block in enumerate(blocks):
            block.stochastic_depth.p = DROP_CONNECT_RATE * index / len(blocks)
            depthwise = [m for m in block.modules() if isinstance(m, nn.Conv2d) and m.groups > 1]
            size = use_static_same_padding(depthwise[0], size)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.features[:4](images)  # stem, stages 1-3: stride 8
        return x, self.features[4:](x)


class PowerBEVImageEncoder(nn.Module):
    """Images ``B x 3 x H x W`` -> lifted features ``B x C x D x H/8 x W/8``: the softmaxed depth
    distribution (D bins) times the C context channels, PowerBEV's ``Encoder`` with
    ``use_depth_distribution``."""

    def __init__(self, trunk: str, context_channels: int, depth_bins: int, pretrained_path: str | None = None,
                 pretrained: str | None = None):
        super().__init__()
        self.trunk = EfficientNetTrunk(trunk, pretrained_path, pretrained)
        self.depth_bins, self.context_channels = depth_bins, context_channels
        c_in = self.trunk.stride8_channels + self.trunk.stride16_channels
        self.fuse = nn.Sequential(
            nn.Conv2d(c_in, FUSED_CHANNELS, 3, padding=1, bias=False), nn.BatchNorm2d(FUSED_CHANNELS),
            nn.ReLU(inplace=True),
            nn.Conv2d(FUSED_CHANNELS, FUSED_CHANNELS, 3, padding=1, bias=False), nn.BatchNorm2d(FUSED_CHANNELS),
            nn.ReLU(inplace=True),
        )
        self.depth_context = nn.Conv2d(FUSED_CHANNELS, depth_bins + context_channels, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        fine, coarse = self.trunk(images)
        # to the stride-8 size (2x when the image is a multiple of 32, as PowerBEV's 224 x 480; its
        # scale_factor=2 then gives the same samples), so any image size works
        coarse = F.interpolate(coarse, size=fine.shape[-2:], mode="bilinear", align_corners=False)
        x = self.depth_context(self.fuse(torch.cat([fine, coarse], dim=1)))
        depth = x[:, : self.depth_bins].softmax(dim=1)
        return depth.unsqueeze(1) * x[:, self.depth_bins: self.depth_bins + self.context_channels].unsqueeze(2)


def bev_frustum(image_size: tuple[int, int], stride: int, depth_bins: tuple[float, float, float]) -> torch.Tensor:
    """``D x h x w x 3`` frustum points (u, v pixels; d metres) of PowerBEV / FIERY: pixels
    ``linspace(0, W - 1, w)`` (the first and last feature cells on the image's edge pixels, not at
    cell centres), depths at the bins' starts ``arange(min, max, step)``."""
    height, width = image_size
    h, w = height // stride, width // stride
    depth = torch.arange(*depth_bins, dtype=torch.float).view(-1, 1, 1).expand(-1, h, w)
    d = depth.shape[0]
    u = torch.linspace(0, width - 1, w, dtype=torch.float).view(1, 1, w).expand(d, h, w)
    v = torch.linspace(0, height - 1, h, dtype=torch.float).view(1, h, 1).expand(d, h, w)
    return torch.stack((u, v, depth), -1)


def frustum_points(frustum: torch.Tensor, intrinsics: torch.Tensor, ego_from_camera: torch.Tensor) -> torch.Tensor:
    """Frustum ``D x h x w x 3``, intrinsics ``B x N x 3 x 3`` (pixels), ego_from_camera
    ``B x N x 4 x 4`` -> points ``B x N x D x h x w x 3`` in the ego frame (metres), computed
    in PowerBEV's order (rotation @ K^-1 applied to (u d, v d, d), then the translation)."""
    rotation, translation = ego_from_camera[..., :3, :3], ego_from_camera[..., :3, 3]
    b, n = translation.shape[:2]
    points = frustum[None, None, ..., None]
    points = torch.cat((points[..., :2, :] * points[..., 2:3, :], points[..., 2:3, :]), -2)
    combined = rotation.matmul(torch.inverse(intrinsics))
    points = combined.view(b, n, 1, 1, 1, 3, 3).matmul(points).squeeze(-1)
    return points + translation.view(b, n, 1, 1, 1, 3)


def splat_to_bev(features: torch.Tensor, points: torch.Tensor, bounds: torch.Tensor,
                 cells: tuple[int, int]) -> torch.Tensor:
    """Lifted features ``B x N x C x D x h x w`` at ``points`` ``B x N x D x h x w x 3`` (ego
    frame, metres) -> BEV features ``B x C x X x Y``, summed per cell.

    ``bounds`` ``3 x 3``: rows (min, max, step) for x, y, z (PowerBEV's LIFT bounds; z is one
    cell, as PowerBEV's projection requires); ``cells``: (X, Y), as Python ints (shapes stay
    known on the meta device, where ``profile`` counts FLOPs). A point's cell is ``(p - min) / step`` truncated
    toward zero, as PowerBEV's ``.long()`` (a point up to one cell below a lower bound lands in
    the first cell); points outside are dropped. One ``index_add`` per sample (PowerBEV sums by a
    cumulative sum over the points sorted by cell: the same sums up to float rounding)."""
    b, n, c = features.shape[:3]
    nx, ny = cells
    index = ((points - bounds[:, 0]) / bounds[:, 2]).long().view(b, -1, 3)  # .long() truncates toward zero
    inside = ((index >= 0) & (index < torch.tensor([nx, ny, 1], device=index.device))).all(-1)
    flat = torch.where(inside, index[..., 0] * ny + index[..., 1], torch.full_like(index[..., 0], nx * ny))
    values = features.permute(0, 1, 3, 4, 5, 2).reshape(b, -1, c)
    # one discarded extra cell for the points outside: shapes stay static
    out = torch.stack([values.new_zeros(nx * ny + 1, c).index_add(0, flat[i], values[i]) for i in range(b)])
    return out[:, :-1].view(b, nx, ny, c).permute(0, 3, 1, 2).contiguous()
