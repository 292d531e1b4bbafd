"""The image side of the reference's OCFNet (github haomo-ai/Cam4DOcc, ``OCFNet_in_Cam4DOcc_V1.1``),
module for module in plain torch: torchvision's ResNet-50 with mmdet's frozen stem, SECOND's FPN
(learned strided convs / deconvs to one stride), BEVDepth's camera-aware depth net with ASPP and a
deformable conv (``torchvision.ops.deform_conv2d``), and the reference's frustum (``lifting:
splat_reference``). Chosen by the ``ocfnet-v1.*`` presets; ``paper`` keeps its own parts
(``cam4docc/models/README.md`` says why)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
import torchvision
from torch import nn
from torchvision.models.resnet import BasicBlock
from torchvision.ops import deform_conv2d

from cam4docc.models.config import ModelConfig
from cam4docc.models.image_encoder import load_trunk_state, load_trunk_weights
from cam4docc.models.lifting import LiftSplat, full_dtype, full_precision
from cam4docc.models.registry import DEPTH_NETS, IMAGE_ENCODERS, LIFTINGS

#: The reference's camera vector: fx, fy, cx, cy (pixels), the image-augmentation rotation and
#: translation entries (identity / zero here: our intrinsics already hold the resize and crop), the
#: BEV-augmentation rotation entries (identity), then lidar_from_camera's 3 x 4 rows.
REFERENCE_CAMERA_PARAMETERS = 27
_AUGMENTATION_IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0)
#: mmdet3d's SECONDFPN normalisation (its default: the reference's config does not set it).
SECOND_FPN_BN = {"eps": 1e-3, "momentum": 0.01}


def reference_camera_parameters(intrinsics: torch.Tensor, lidar_from_camera: torch.Tensor) -> torch.Tensor:
    """Intrinsics ``B x 3 x 3`` (pixels) and ``lidar_from_camera`` ``B x 4 x 4`` (metres) -> the
    reference's ``B x 27`` depth-net input (``get_mlp_input``), unnormalised as it is."""
    k = intrinsics
    focal_centre = torch.stack([k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2]], dim=-1)
    augmentation = k.new_tensor(_AUGMENTATION_IDENTITY).expand(len(k), -1)
    return torch.cat([focal_centre, augmentation, lidar_from_camera[:, :3, :4].flatten(1)], dim=-1)


class SecondFPNNeck(nn.Module):
    """SECOND's FPN on the four trunk levels (strides 4, 8, 16, 32): each brought to ``stride`` by a
    learned strided conv (finer levels) or transposed conv (the others; kernel = stride, no bias) +
    BatchNorm + ReLU, then concatenated: ``B x 4 c x H/stride x W/stride``."""

    def __init__(self, in_channels: tuple[int, ...], channels: int, stride: int = 16):
        super().__init__()
        blocks = []
        for level_channels, level_stride in zip(in_channels, (4, 8, 16, 32)):
            if level_stride < stride:
                k = stride // level_stride
                resample = nn.Conv2d(level_channels, channels, k, stride=k, bias=False)
            else:
                k = level_stride // stride
                resample = nn.ConvTranspose2d(level_channels, channels, k, stride=k, bias=False)
            blocks.append(nn.Sequential(resample, nn.BatchNorm2d(channels, **SECOND_FPN_BN), nn.ReLU(inplace=True)))
        self.deblocks = nn.ModuleList(blocks)

    def forward(self, levels: list[torch.Tensor]) -> torch.Tensor:
        return torch.cat([block(x) for block, x in zip(self.deblocks, levels)], dim=1)


class ResNetTrunkSecondFPN(nn.Module):
    """A torchvision ResNet ``trunk`` (its four stages' outputs) -> ``neck``, with mmdet's
    ``frozen_stages=0`` as ``frozen_stem``: the stem's conv and BatchNorm are not trained and the
    BatchNorm keeps its running statistics in training. Subclasses build ``trunk`` and ``neck``,
    then call ``_finish``."""

    def _finish(self, fpn_channels: int, frozen_stem: bool) -> None:
        self.frozen_stem = frozen_stem
        self.out_channels = 4 * fpn_channels
        if frozen_stem:
            for parameter in (*self.trunk.conv1.parameters(), *self.trunk.bn1.parameters()):
                parameter.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen_stem:
            self.trunk.bn1.eval()
        return self

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        t = self.trunk
        x = t.maxpool(t.relu(t.bn1(t.conv1(images))))
        levels = []
        for layer in (t.layer1, t.layer2, t.layer3, t.layer4):
            x = layer(x)
            levels.append(x)
        return self.neck(levels)


class ResNetSecondFPNEncoder(ResNetTrunkSecondFPN):
    """Images ``B x 3 x H x W`` (ImageNet-normalised) -> ``B x 4 fpn_channels x H/16 x W/16``:
    torchvision's ResNet-50 (mmdet's ResNet-50 has the same layers and parameter names) ->
    ``SecondFPNNeck``. ``frozen_stem`` (mmdet's ``frozen_stages=0``, the reference's): the stem's
    conv and BatchNorm are not trained and the BatchNorm keeps its running statistics in training."""

    def __init__(self, fpn_channels: int, feature_stride: int, frozen_stem: bool = True,
                 pretrained_path: str | None = None, pretrained: str | None = None):
        super().__init__()
        self.trunk = torchvision.models.resnet50(weights=None)
        if pretrained_path:
            load_trunk_weights(self.trunk, pretrained_path)
        elif pretrained == "imagenet":
            from cam4docc.models.image_encoder import imagenet_state_dict

            load_trunk_state(self.trunk, imagenet_state_dict("resnet50"), "model.pretrained=imagenet")
        del self.trunk.fc, self.trunk.avgpool
        self.neck = SecondFPNNeck((256, 512, 1024, 2048), fpn_channels, feature_stride)
        self._finish(fpn_channels, frozen_stem)


@IMAGE_ENCODERS.register("resnet50_secondfpn")
def _resnet50_secondfpn(cfg: ModelConfig) -> nn.Module:
    return ResNetSecondFPNEncoder(cfg.fpn_channels, cfg.feature_stride, cfg.frozen_stem, cfg.pretrained_path,
                                  cfg.pretrained)


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling (DeepLab v3, as BEVDepth's depth net): 1 x 1 and 3 x 3 convs
    at dilations 6, 12, 18 and a global-pooled branch, each + BatchNorm + ReLU, concatenated, fused
    by a 1 x 1 conv + BatchNorm + ReLU, then dropout 0.5. ``B x C x h x w`` -> ``B x mid x h x w``."""

    DILATIONS = (1, 6, 12, 18)

    def __init__(self, channels: int, mid_channels: int):
        super().__init__()

        def branch(kernel: int, dilation: int) -> nn.Sequential:
            padding = 0 if kernel == 1 else dilation
            return nn.Sequential(nn.Conv2d(channels, mid_channels, kernel, padding=padding, dilation=dilation,
                                           bias=False), nn.BatchNorm2d(mid_channels), nn.ReLU())

        self.branches = nn.ModuleList([branch(1 if d == 1 else 3, d) for d in self.DILATIONS])
        self.global_branch = nn.Sequential(nn.AdaptiveAvgPool2d((1, 1)), nn.Conv2d(channels, mid_channels, 1,
                                           bias=False), nn.BatchNorm2d(mid_channels), nn.ReLU())
        self.fuse = nn.Sequential(nn.Conv2d(5 * mid_channels, mid_channels, 1, bias=False),
                                  nn.BatchNorm2d(mid_channels), nn.ReLU(), nn.Dropout(0.5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs = [branch(x) for branch in self.branches]
        pooled = F.interpolate(self.global_branch(x), size=outs[-1].shape[2:], mode="bilinear", align_corners=True)
        return self.fuse(torch.cat([*outs, pooled], dim=1))


class DeformConv2d(nn.Module):
    """A 3 x 3 deformable conv (DCN v1, mmcv's ``DCN`` with ``groups`` conv groups and one offset
    group): a conv predicts (dy, dx) per kernel tap (zero-initialised), then
    ``torchvision.ops.deform_conv2d`` (no bias). ``B x C x h x w`` -> ``B x out x h x w``."""

    def __init__(self, in_channels: int, out_channels: int, groups: int = 4, kernel: int = 3):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels // groups, kernel, kernel))
        nn.init.kaiming_uniform_(self.weight, nonlinearity="relu")
        self.offset = nn.Conv2d(in_channels, 2 * kernel * kernel, kernel, padding=kernel // 2)
        nn.init.zeros_(self.offset.weight)
        nn.init.zeros_(self.offset.bias)
        self.padding = kernel // 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return deform_conv2d(x, self.offset(x), self.weight, padding=self.padding)


class CameraGate(nn.Module):
    """BEVDepth's camera-aware squeeze-excitation: an MLP of the (normalised) camera vector, two
    1 x 1 convs, a sigmoid gate on the features. ``x`` ``B x C x h x w``, ``cameras`` ``B x K``."""

    def __init__(self, camera_channels: int, channels: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(camera_channels, channels), nn.ReLU(), nn.Dropout(0.0),
                                 nn.Linear(channels, channels), nn.Dropout(0.0))
        self.reduce = nn.Conv2d(channels, channels, 1)
        self.expand = nn.Conv2d(channels, channels, 1)

    def forward(self, x: torch.Tensor, cameras: torch.Tensor) -> torch.Tensor:
        gate = self.expand(F.relu(self.reduce(self.mlp(cameras)[..., None, None])))
        return x * torch.sigmoid(gate)


class BEVDepthReferenceNet(nn.Module):
    """The reference's depth net (BEVDepth's ``DepthNet``): features ``B x Cin x h x w`` and the
    27-value camera vector (``encode_cameras``) -> depth logits ``B x D x h x w`` and context
    ``B x C x h x w``. A 3 x 3 reduction (+ BatchNorm, ReLU), GroupNorm(9) on the camera vector, a
    camera gate for each branch; context: a 1 x 1 conv; depth: 3 residual blocks, ASPP, a 4-group
    deformable 3 x 3 conv and a 1 x 1 conv."""

    def __init__(self, in_channels: int, mid_channels: int, context_channels: int, depth_bins: int):
        super().__init__()
        self.reduce = nn.Sequential(nn.Conv2d(in_channels, mid_channels, 3, padding=1),
                                    nn.BatchNorm2d(mid_channels), nn.ReLU(inplace=True))
        self.camera_norm = nn.GroupNorm(9, REFERENCE_CAMERA_PARAMETERS)
        self.context_gate = CameraGate(REFERENCE_CAMERA_PARAMETERS, mid_channels)
        self.depth_gate = CameraGate(REFERENCE_CAMERA_PARAMETERS, mid_channels)
        self.context = nn.Conv2d(mid_channels, context_channels, 1)
        self.depth = nn.Sequential(
            *[BasicBlock(mid_channels, mid_channels) for _ in range(3)],
            ASPP(mid_channels, mid_channels),
            DeformConv2d(mid_channels, mid_channels, groups=4),
            nn.Conv2d(mid_channels, depth_bins, 1),
        )

    @staticmethod
    def encode_cameras(intrinsics: torch.Tensor, lidar_from_camera: torch.Tensor, image_size) -> torch.Tensor:
        """The camera vector this net reads (``reference_camera_parameters``)."""
        return reference_camera_parameters(intrinsics, lidar_from_camera)

    def forward(self, features: torch.Tensor, cameras: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cameras = self.camera_norm(cameras)
        x = self.reduce(features)
        context = self.context(self.context_gate(x, cameras))
        depth = self.depth(self.depth_gate(x, cameras))
        return depth, context


@DEPTH_NETS.register("bevdepth_reference")
def _bevdepth_reference(cfg: ModelConfig, in_channels: int) -> nn.Module:
    return BEVDepthReferenceNet(in_channels, cfg.depth_net_channels, cfg.context_channels, cfg.num_depth_bins)


class ReferenceLiftSplat(LiftSplat):
    """``LiftSplat`` with the reference's frustum and voxel index (``lifting: splat_reference``):
    pixels ``linspace(0, W - 1, w)`` x ``linspace(0, H - 1, h)`` (not the feature cells' centres),
    depths at the bins' starts (not their centres), the camera -> LiDAR map as
    ``R K^-1 (u d, v d, d) + t``, and voxel indices truncated toward zero (points up to one voxel
    below the grid's lower bounds fall into its first voxels; ``floor`` would drop them)."""

    def __init__(self, cfg: ModelConfig, in_channels: int):
        super().__init__(cfg, in_channels)
        height, width = cfg.image_size
        h, w = cfg.feature_size
        low, high, step = cfg.depth_bins
        depths = torch.arange(low, high, step, dtype=torch.float32)[: cfg.num_depth_bins]
        u = torch.linspace(0, width - 1, w).view(1, 1, w).expand(len(depths), h, w)
        v = torch.linspace(0, height - 1, h).view(1, h, 1).expand(len(depths), h, w)
        pixels = torch.stack([u, v], dim=-1).reshape(-1, 2)
        self.register_buffer("frustum_pixels", pixels, persistent=False)
        self.register_buffer("frustum_depths", depths[:, None, None].expand(-1, h, w).reshape(-1), persistent=False)
        grid = self.grid
        size = torch.full((3,), grid.voxel_size, dtype=torch.float32)
        centre = torch.tensor(grid.lower, dtype=torch.float32) + size / 2.0
        self.register_buffer("voxel_lower", centre - size / 2.0, persistent=False)  # in float32, as the reference
        self.register_buffer("voxel_size", size, persistent=False)

    def points(self, intrinsics: torch.Tensor, lidar_from_camera: torch.Tensor) -> torch.Tensor:
        """Frustum points ``I x P x 3`` in each image's LIDAR_TOP frame (metres), in float32 as the
        reference (also in a model run in double: the voxel each point falls in is float32's)."""
        d = self.frustum_depths.float()[:, None]
        camera = torch.cat([self.frustum_pixels.float() * d, d], dim=-1)  # P x 3: (u d, v d, d)
        combine = lidar_from_camera[:, :3, :3] @ torch.inverse(intrinsics)
        return (combine[:, None] @ camera[None, :, :, None]).squeeze(-1) + lidar_from_camera[:, None, :3, 3]

    def forward(self, features, intrinsics, lidar_from_camera, num_volumes):
        images = features.shape[0]
        depth_logits, context, outputs = self.image_outputs(features, intrinsics, lidar_from_camera)
        dtype = full_dtype(features)  # float32 (float64 in a model run in double: the features only)
        with full_precision(features.device):
            probabilities, context = depth_logits.to(dtype).softmax(dim=1), context.to(dtype)
            lifted = probabilities.unsqueeze(-1) * context.permute(0, 2, 3, 1).unsqueeze(1)
            points = self.points(intrinsics.float(), lidar_from_camera.float())
            index = ((points - self.voxel_lower.float()) / self.voxel_size.float()).long()  # truncation toward zero
            volumes = self.pool(lifted.flatten(1, 3), index, num_volumes,
                                torch.arange(images, device=features.device) // (images // num_volumes))
        return volumes, outputs

    def pool(self, features: torch.Tensor, index: torch.Tensor, num_volumes: int,
             volume_of_image: torch.Tensor) -> torch.Tensor:
        """``features`` ``I x P x C`` summed into their voxels ``index`` ``I x P x 3`` (int64; outside
        the grid: dropped) -> ``num_volumes x C x X x Y x Z``."""
        nx, ny, nz = self.grid.shape
        inside = ((index >= 0) & (index < torch.tensor([nx, ny, nz], device=index.device))).all(-1)
        flat = ((volume_of_image[:, None] * nx + index[..., 0]) * ny + index[..., 1]) * nz + index[..., 2]
        flat = torch.where(inside, flat, torch.full_like(flat, num_volumes * nx * ny * nz))
        channels = features.shape[-1]
        pooled = features.new_zeros(num_volumes * nx * ny * nz + 1, channels)
        pooled = pooled.index_add(0, flat.reshape(-1), features.reshape(-1, channels))
        return pooled[:-1].view(num_volumes, nx, ny, nz, channels).permute(0, 4, 1, 2, 3)


@LIFTINGS.register("splat_reference")
def _splat_reference(cfg: ModelConfig, in_channels: int) -> LiftSplat:
    return ReferenceLiftSplat(cfg, in_channels)
