"""2D -> 3D lifting (Lift-Splat-Shoot): a depth distribution and context per image feature pixel
(a BEVDepth-style depth net), their outer product placed on the frustum points, and voxel pooling
by scatter-add on the voxel grid (no custom op: the same code on CPU, GPU and the meta device)."""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models.resnet import BasicBlock

from cam4docc import geometry
from cam4docc.models.config import ModelConfig
from cam4docc.models.registry import DEPTH_NETS, LIFTINGS

#: fx/W, fy/H, cx/W, cy/H, the 3 x 3 rotation and the translation / 10 m of lidar_from_camera.
CAMERA_PARAMETERS = 16


def full_precision(device: torch.device):
    """A context that disables autocast: geometry and pooling stay float32 (bf16 would round
    50 m to 0.25 m, and fp16 sums of many points lose precision)."""
    if device.type in ("cpu", "cuda"):
        return torch.autocast(device_type=device.type, enabled=False)
    return contextlib.nullcontext()


def full_dtype(x: torch.Tensor) -> torch.dtype:
    """float32, or float64 for a float64 ``x`` (a model run in double, as the side-by-side
    one-step check does): the precision geometry, pooling and losses compute in."""
    return torch.promote_types(x.dtype, torch.float32)


def camera_parameters(
    intrinsics: torch.Tensor, lidar_from_camera: torch.Tensor, image_size: tuple[int, int]
) -> torch.Tensor:
    """Intrinsics ``B x 3 x 3`` (pixels) and ``lidar_from_camera`` ``B x 4 x 4`` (metres) ->
    ``B x 16`` roughly unit-scale numbers for the camera-aware depth net."""
    height, width = image_size
    scale = intrinsics.new_tensor([width, height, width, height])
    focal_centre = torch.stack(
        [intrinsics[:, 0, 0], intrinsics[:, 1, 1], intrinsics[:, 0, 2], intrinsics[:, 1, 2]], dim=-1
    ) / scale
    rotation = lidar_from_camera[:, :3, :3].flatten(1)
    translation = lidar_from_camera[:, :3, 3] / 10.0
    return torch.cat([focal_centre, rotation, translation], dim=-1)


class BEVDepthNet(nn.Module):
    """BEVDepth-style depth net: features ``B x Cin x h x w`` and camera parameters ``B x 16`` ->
    depth logits ``B x D x h x w`` and context ``B x C x h x w``. A 3 x 3 reduction, camera-aware
    channel gates (an MLP of the camera parameters, as BEVDepth's SE layers), a 1 x 1 context
    conv, and residual blocks + 1 x 1 conv for depth. (BEVDepth's ASPP and deformable conv are
    left out: they need ops the meta-device FLOP count and plain torch lack.)"""

    def __init__(self, in_channels: int, mid_channels: int, context_channels: int, depth_bins: int, num_blocks: int):
        super().__init__()
        self.reduce = nn.Sequential(
            nn.Conv2d(in_channels, mid_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(mid_channels),
            nn.ReLU(inplace=True),
        )

        def gate() -> nn.Module:
            return nn.Sequential(
                nn.Linear(CAMERA_PARAMETERS, mid_channels), nn.ReLU(inplace=True), nn.Linear(mid_channels, mid_channels)
            )

        self.context_gate, self.depth_gate = gate(), gate()
        self.context = nn.Conv2d(mid_channels, context_channels, 1)
        self.depth_blocks = nn.Sequential(*[BasicBlock(mid_channels, mid_channels) for _ in range(num_blocks)])
        self.depth = nn.Conv2d(mid_channels, depth_bins, 1)

    def forward(self, features: torch.Tensor, cameras: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.reduce(features)
        context = self.context(x * torch.sigmoid(self.context_gate(cameras))[..., None, None])
        depth = self.depth(self.depth_blocks(x * torch.sigmoid(self.depth_gate(cameras))[..., None, None]))
        return depth, context


class LSSDepthNet(nn.Module):
    """The original LSS head: one 1 x 1 conv -> depth logits ``B x D x h x w`` and context
    ``B x C x h x w`` (camera parameters unused)."""

    def __init__(self, in_channels: int, context_channels: int, depth_bins: int):
        super().__init__()
        self.depth_bins = depth_bins
        self.head = nn.Conv2d(in_channels, depth_bins + context_channels, 1)

    def forward(self, features: torch.Tensor, cameras: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.head(features)
        return out[:, : self.depth_bins], out[:, self.depth_bins :]


@DEPTH_NETS.register("bevdepth")
def _bevdepth(cfg: ModelConfig, in_channels: int) -> nn.Module:
    return BEVDepthNet(
        in_channels, cfg.depth_net_channels, cfg.context_channels, cfg.num_depth_bins, cfg.depth_net_blocks
    )


@DEPTH_NETS.register("lss")
def _lss(cfg: ModelConfig, in_channels: int) -> nn.Module:
    return LSSDepthNet(in_channels, cfg.context_channels, cfg.num_depth_bins)


def cell_centres(height: int, width: int, stride: int, device=None) -> torch.Tensor:
    """Pixel coordinates (u, v; input-image pixels, pixel centres at integers) of the centres of
    the ``height`` x ``width`` cells of ``stride`` x ``stride`` pixels: ``height width x 2``,
    row-major."""
    v = torch.arange(height, device=device, dtype=torch.float32) * stride + (stride - 1) / 2
    u = torch.arange(width, device=device, dtype=torch.float32) * stride + (stride - 1) / 2
    return torch.stack(torch.meshgrid(u, v, indexing="xy"), dim=-1).reshape(-1, 2)


def frustum_pixels_and_depths(cfg: ModelConfig, stride: int | None = None,
                               device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """The frustum points of one camera, flattened in (D, h, w) order: pixel coordinates ``P x 2``
    (u, v of the centre of each ``stride`` x ``stride`` pixel cell, input-image pixels; by default
    the feature cells) and depths ``P`` (bin centres, metres), ``P = D * h * w`` with
    h, w = image size / stride. Depth bin k covers [min + k step, min + (k + 1) step)."""
    low, _, step = cfg.depth_bins
    s = cfg.feature_stride if stride is None else stride
    h, w = cfg.image_size[0] // s, cfg.image_size[1] // s
    depths = low + (torch.arange(cfg.num_depth_bins, device=device, dtype=torch.float32) + 0.5) * step
    return cell_centres(h, w, s, device).repeat(len(depths), 1), depths.repeat_interleave(h * w)


def voxel_pool(
    features: torch.Tensor,
    points: torch.Tensor,
    grid: geometry.VoxelGrid,
    num_volumes: int,
    volume_of_image: torch.Tensor,
) -> torch.Tensor:
    """Sum point features into voxels by scatter-add.

    ``features`` ``I x P x C`` and ``points`` ``I x P x 3`` (metres, the grid's frame) for I images;
    ``volume_of_image`` ``I`` (int64) says which of ``num_volumes`` volumes each image adds to.
    Points outside the grid go to one discarded extra cell (no boolean indexing, so shapes stay
    static and the meta device works). Returns ``num_volumes x C x X x Y x Z``."""
    nx, ny, nz = grid.shape
    num_voxels = nx * ny * nz
    flat, inside = geometry.torch_flat_voxel_index(grid, points)
    discarded = torch.full_like(flat, num_volumes * num_voxels)  # the extra cell
    flat = torch.where(inside, flat + volume_of_image[:, None] * num_voxels, discarded)
    channels = features.shape[-1]
    pooled = features.new_zeros(num_volumes * num_voxels + 1, channels)
    pooled = pooled.index_add(0, flat.reshape(-1), features.reshape(-1, channels))
    return pooled[:-1].view(num_volumes, nx, ny, nz, channels).permute(0, 4, 1, 2, 3)


class ImageOutputs(nn.Module):
    """What every lifting computes per image first: the depth net's depth logits ``I x D x h x w``
    and context ``I x C x h x w`` and, with ``cfg.semantic`` on, the class logits of the
    image-space class head, from features ``I x Cin x h x w``."""

    def __init__(self, cfg: ModelConfig, in_channels: int):
        super().__init__()
        self.depth_net = DEPTH_NETS.get(cfg.depth_net)(cfg, in_channels)
        self.semantic = cfg.semantic
        self.num_classes = cfg.num_classes
        self.semantic_head = nn.Conv2d(in_channels, cfg.num_classes, 1) if cfg.semantic != "none" else None
        self.channels = cfg.lifted_channels
        self.grid = cfg.voxel_grid()
        self.image_size = tuple(cfg.image_size)

    def image_outputs(self, features: torch.Tensor, intrinsics: torch.Tensor, lidar_from_camera: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """(depth logits, context, {"depth_logits"[, "semantic_logits"]})."""
        encode_cameras = getattr(self.depth_net, "encode_cameras", camera_parameters)  # a depth net may have its own
        dtype = full_dtype(features)
        depth_logits, context = self.depth_net(
            features, encode_cameras(intrinsics.to(dtype), lidar_from_camera.to(dtype), self.image_size)
        )
        outputs = {"depth_logits": depth_logits}
        if self.semantic_head is not None:
            outputs["semantic_logits"] = self.semantic_head(features)
        return depth_logits, context, outputs


class LiftSplat(ImageOutputs):
    """Image features -> voxel features in each image's own LIDAR_TOP frame (``model.lifting=splat``).

    ``forward(features, intrinsics, lidar_from_camera, num_volumes)``: features ``I x Cin x h x w``
    of I = num_volumes x N images (ordered volume-major), intrinsics ``I x 3 x 3`` (pixels),
    lidar_from_camera ``I x 4 x 4`` (metres) -> volumes ``num_volumes x C x X' x Y' x Z'``
    (C = ``cfg.lifted_channels``) and the per-image outputs at the feature stride: depth logits
    ``depth_logits`` ``I x D x h x w`` and, with ``cfg.semantic`` on, class logits
    ``semantic_logits`` ``I x num_classes x h x w`` (their softmax lifted beside the context when
    it is "lift"). With ``cfg.lift_stride`` below the feature stride, the depth distribution and
    the context are bilinearly upsampled to the frustum's pixel cells before the outer product."""

    def __init__(self, cfg: ModelConfig, in_channels: int):
        super().__init__(cfg, in_channels)
        self.mean_pooling = cfg.voxel_pooling == "mean"
        self.upsample = cfg.feature_stride // cfg.frustum_stride
        pixels, depths = frustum_pixels_and_depths(cfg, cfg.frustum_stride)
        self.register_buffer("frustum_pixels", pixels, persistent=False)
        self.register_buffer("frustum_depths", depths, persistent=False)

    def forward(
        self, features: torch.Tensor, intrinsics: torch.Tensor, lidar_from_camera: torch.Tensor, num_volumes: int
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        images = features.shape[0]
        depth_logits, context, outputs = self.image_outputs(features, intrinsics, lidar_from_camera)
        intrinsics, lidar_from_camera = intrinsics.float(), lidar_from_camera.float()
        with full_precision(features.device):
            probabilities, context = depth_logits.float().softmax(dim=1), context.float()
            if self.semantic == "lift":
                context = torch.cat([context, outputs["semantic_logits"].float().softmax(dim=1)], dim=1)
            if self.upsample > 1:  # a convex combination of distributions is one: no renormalising
                probabilities, context = (
                    F.interpolate(x, scale_factor=self.upsample, mode="bilinear", align_corners=False)
                    for x in (probabilities, context)
                )
            # Outer product depth x context at every frustum point, (D, h, w) order: I x P x C.
            lifted = probabilities.unsqueeze(-1) * context.permute(0, 2, 3, 1).unsqueeze(1)
            camera_points = geometry.torch_unproject(self.frustum_pixels, self.frustum_depths, intrinsics)
            points = geometry.torch_transform_points(lidar_from_camera, camera_points)
            volume_of_image = torch.arange(images, device=features.device) // (images // num_volumes)
            volumes = voxel_pool(lifted.flatten(1, 3), points, self.grid, num_volumes, volume_of_image)
            if self.mean_pooling:  # each voxel's number of frustum points (geometry only: no gradient)
                counts = voxel_pool(points.new_ones(*points.shape[:2], 1), points, self.grid, num_volumes,
                                    volume_of_image)
                volumes = volumes / counts.clamp_min(1.0)
        return volumes, outputs

    def analytic_flops(self, num_images: int) -> dict[str, int]:
        """FLOPs of the element-wise work torch's FLOP counter skips, per forward of
        ``num_images`` images: the depth x context outer product (1 multiply per point and
        channel) and the scatter-add (1 add per point and channel)."""
        points, channels = num_images * self.frustum_depths.numel(), self.channels
        return {"lift_outer_product": points * channels, "voxel_pool_scatter_add": points * channels}


@LIFTINGS.register("splat")
def _splat(cfg: ModelConfig, in_channels: int) -> LiftSplat:
    return LiftSplat(cfg, in_channels)
