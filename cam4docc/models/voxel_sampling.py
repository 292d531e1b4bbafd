"""2D -> 3D lifting by sampling (ours, not the paper's; ``model.lifting=sample``): every voxel of
the grid looks itself up in every image instead of the images' frustum points being scattered
into the voxels (LSS, ``model.lifting=splat``).

Per image and voxel centre ``p`` (metres, the image's LIDAR_TOP frame):
1. camera point ``q = camera_from_lidar p``; its depth is ``q_z`` (metres along the optical axis,
   the LSS depth) and its pixel ``(u, v) = K q / q_z``;
2. the context (and, with ``semantic=lift``, the class probabilities) bilinearly sampled at
   ``(u, v)``, times the depth distribution's probability at ``(u, v, q_z)`` (trilinear between
   the bins' centres): LSS's depth x context outer product, read back at every voxel, so no voxel
   in view is left without a feature (``splat`` at one point per 8 x 14 cell reached half the far
   GMO voxels) and the same object gives the same features near and far;
3. summed over the cameras of its frame.

With ``ray_heights`` > 0 (and ``semantic=lift``), each voxel also gets the class probabilities
seen along its rays, without the depth weight, at that many heights spread through the voxel and
averaged over the cameras that see it (zero where none does): where the depth net is unsure
(beyond ~15 m on the synthetic world), the pixel that shows a voxel's lowest part still says
whether an object stands there or in front of it, and the 3D part can cut the ray where the
object's footprint begins (inverse perspective mapping, done by the sampling)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from cam4docc import geometry
from cam4docc.models.config import ModelConfig
from cam4docc.models.lifting import ImageOutputs, full_precision
from cam4docc.models.registry import LIFTINGS
from cam4docc.models.warp import voxel_centres

#: Camera points nearer than this (metres along the optical axis) are not seen by that camera.
MIN_DEPTH = 0.1
#: Normalised image coordinate of "not in this image" (grid_sample's zero padding reads 0 there).
OUTSIDE = 2.0


def voxel_heights(grid: geometry.VoxelGrid, heights: int = 1, device=None) -> torch.Tensor:
    """``X Y Z heights x 3`` points (metres, the grid's frame): per voxel (x-major, then y, z)
    ``heights`` points evenly spread through its height (bottom to top, each at the centre of its
    share; one: the voxel centre, ``warp.voxel_centres``)."""
    centres = voxel_centres(grid, device).reshape(-1, 1, 3)
    offsets = ((torch.arange(heights, device=device, dtype=torch.float32) + 0.5) / heights - 0.5) * grid.voxel_size
    points = centres.repeat(1, heights, 1)
    points[..., 2] += offsets
    return points.reshape(-1, 3)


def image_coordinates(points: torch.Tensor, intrinsics: torch.Tensor, lidar_from_camera: torch.Tensor,
                      image_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Points ``P x 3`` (metres, LIDAR_TOP) seen by I cameras (intrinsics ``I x 3 x 3`` in pixels of
    ``image_size`` (H, W), ``lidar_from_camera`` ``I x 4 x 4``) -> grid_sample coordinates
    ``I x P x 2`` (u, v normalised to [-1, 1] over the image, ``align_corners=False``; ``OUTSIDE``
    behind the camera) and depths ``I x P`` (metres along the optical axis)."""
    height, width = image_size
    camera = geometry.torch_transform_points(geometry.torch_invert_transform(lidar_from_camera), points)
    depth = camera[..., 2]
    in_front = depth > MIN_DEPTH
    pixels = camera @ intrinsics.transpose(-1, -2)  # u z, v z, z
    pixels = pixels[..., :2] / torch.where(in_front, depth, torch.ones_like(depth))[..., None]
    # Pixel centres at integers: pixel u spans [u - 0.5, u + 0.5), the image [-0.5, W - 0.5).
    normalised = (pixels + 0.5) / pixels.new_tensor([width, height]) * 2 - 1
    return torch.where(in_front[..., None], normalised, torch.full_like(normalised, OUTSIDE)), depth


class VoxelSampling(ImageOutputs):
    """Image features -> voxel features in each image's own LIDAR_TOP frame, by sampling.

    ``forward(features, intrinsics, lidar_from_camera, num_volumes)`` as ``LiftSplat.forward``:
    features ``I x Cin x h x w`` of I = num_volumes x N images (volume-major), intrinsics
    ``I x 3 x 3`` (pixels), ``lidar_from_camera`` ``I x 4 x 4`` (metres) -> volumes
    ``num_volumes x C x X' x Y' x Z'`` (C = ``cfg.lifted_channels``: the depth-weighted context
    [and class probabilities], then [the ray class probabilities at ``ray_heights`` heights,
    bottom first]) and the per-image outputs (``depth_logits``, [``semantic_logits``])."""

    def __init__(self, cfg: ModelConfig, in_channels: int):
        super().__init__(cfg, in_channels)
        self.low, _, self.step = cfg.depth_bins
        self.ray_heights = cfg.ray_heights
        self.register_buffer("centres", voxel_heights(self.grid), persistent=False)
        self.register_buffer("ray_points", voxel_heights(self.grid, max(cfg.ray_heights, 1)), persistent=False)

    def forward(
        self, features: torch.Tensor, intrinsics: torch.Tensor, lidar_from_camera: torch.Tensor, num_volumes: int
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        depth_logits, context, outputs = self.image_outputs(features, intrinsics, lidar_from_camera)
        images, bins = depth_logits.shape[:2]
        intrinsics, lidar_from_camera = intrinsics.float(), lidar_from_camera.float()
        with full_precision(features.device):
            probabilities = depth_logits.float().softmax(dim=1)
            classes = outputs["semantic_logits"].float().softmax(dim=1) if self.semantic == "lift" else None
            context = context.float() if classes is None else torch.cat([context.float(), classes], dim=1)
            uv, depth = image_coordinates(self.centres, intrinsics, lidar_from_camera, self.image_size)
            sampled = F.grid_sample(context, uv[:, None], align_corners=False)[:, :, 0]  # I x C x V
            # Bin k's centre is at (k + 0.5) / D of the normalised depth axis (align_corners=False).
            bin_coordinate = ((depth - self.low) / self.step) / bins * 2 - 1
            where = torch.cat([uv, bin_coordinate[..., None]], dim=-1)[:, None, None]  # I x 1 x 1 x V x 3
            weight = F.grid_sample(probabilities[:, None], where, align_corners=False)[:, :, 0, 0]  # I x 1 x V
            lifted = (sampled * weight).view(num_volumes, images // num_volumes, -1, uv.shape[1]).sum(dim=1)
            if self.ray_heights > 0:
                lifted = torch.cat([lifted, self.ray_classes(classes, intrinsics, lidar_from_camera, num_volumes)],
                                   dim=1)
        return lifted.view(num_volumes, -1, *self.grid.shape), outputs

    def ray_classes(self, classes: torch.Tensor, intrinsics: torch.Tensor, lidar_from_camera: torch.Tensor,
                    num_volumes: int) -> torch.Tensor:
        """Class probabilities ``I x K x h x w`` -> ``num_volumes x (K heights) x V``: at each of the
        ``ray_heights`` points of each voxel, the mean over the cameras that see it (0 where none)."""
        uv, _ = image_coordinates(self.ray_points, intrinsics, lidar_from_camera, self.image_size)
        sampled = F.grid_sample(classes, uv[:, None], align_corners=False)[:, :, 0]  # I x K x V H
        seen = (uv.abs() <= 1).all(dim=-1).float()[:, None]  # I x 1 x V H
        per_volume = classes.shape[0] // num_volumes
        total = sampled.view(num_volumes, per_volume, *sampled.shape[1:]).sum(dim=1)
        cameras = seen.view(num_volumes, per_volume, *seen.shape[1:]).sum(dim=1)
        mean = total / cameras.clamp_min(1.0)  # num_volumes x K x V H
        return mean.view(num_volumes, classes.shape[1], -1, self.ray_heights).transpose(2, 3).flatten(1, 2)

    def analytic_flops(self, num_images: int) -> dict[str, int]:
        """FLOPs of the element-wise sampling torch's FLOP counter skips, per forward of
        ``num_images`` images: bilinear (4 taps x 2) per voxel and channel, trilinear (8 x 2) for
        the depth weight, the product, and the ray samples."""
        voxels = self.centres.shape[0]
        channels = self.channels - self.num_classes * self.ray_heights
        flops = {"sample_context": num_images * voxels * channels * 9, "sample_depth": num_images * voxels * 16}
        if self.ray_heights > 0:
            flops["sample_rays"] = num_images * self.ray_points.shape[0] * self.num_classes * 8
        return flops


@LIFTINGS.register("sample")
def _sample(cfg: ModelConfig, in_channels: int) -> VoxelSampling:
    return VoxelSampling(cfg, in_channels)
