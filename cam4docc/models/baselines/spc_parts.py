"""The SPC baseline's parts: range images of point sets and back, a range-image U-Net with
circular padding in azimuth (the PCPNet manner: frames stacked as channels), a batched Chamfer
distance, voxel look-up of point labels, and the one-hot voxelisation of labelled points."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cam4docc import geometry


def points_to_range_image(
    points: torch.Tensor, valid: torch.Tensor, shape: tuple[int, int], fov_degrees: tuple[float, float],
    max_range: float,
) -> torch.Tensor:
    """Points ``B x P x 3`` (metres, about the origin) with ``valid`` ``B x P`` (bool) -> range
    image ``B x H_r x W_r`` (metres, 0 = no point): the nearest valid point within the field of
    view and ``max_range`` per pixel, as a LiDAR sees it. Not differentiable (a target / input)."""
    batch = points.shape[0]
    height, width = shape
    row, column, distance, inside = geometry.torch_range_image_pixels(points.float(), shape, fov_degrees)
    keep = valid & inside & (distance <= max_range) & torch.isfinite(distance)
    flat = row * width + column + torch.arange(batch, device=points.device)[:, None] * (height * width)
    # points that are not kept go to one extra cell that is dropped
    flat = torch.where(keep, flat, torch.full_like(flat, batch * height * width))
    nearest = torch.full((batch * height * width + 1,), float("inf"), device=points.device)
    nearest = nearest.scatter_reduce(0, flat.reshape(-1), distance.reshape(-1).detach(), "amin")
    image = nearest[:-1].view(batch, height, width)
    return torch.where(torch.isfinite(image), image, torch.zeros_like(image))


def range_image_to_points(ranges: torch.Tensor, fov_degrees: tuple[float, float]) -> torch.Tensor:
    """Range images ``... x H_r x W_r`` (metres) -> points ``... x H_r x W_r x 3`` (metres) along
    the pixel-centre rays; differentiable in the ranges."""
    directions = geometry.torch_range_image_directions(tuple(ranges.shape[-2:]), fov_degrees, ranges.device)
    return ranges[..., None] * directions


class RangeConv(nn.Module):
    """3 x 3 conv + BN + ReLU on range images ``B x C x H_r x W_r``: circular padding in azimuth
    (the image wraps around at yaw = +-pi), zeros in elevation; ``stride`` 1 or 2."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, stride=stride, bias=False)
        self.norm = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.pad(F.pad(x, (1, 1, 0, 0), mode="circular"), (0, 0, 1, 1))
        return F.relu(self.norm(self.conv(x)), inplace=True)


class RangeUNet(nn.Module):
    """``B x Cin x H_r x W_r`` -> ``B x Cout x H_r x W_r``: two stride-2 stages down (channels c,
    2c, 4c), bilinear upsampling with skip connections back up; H_r, W_r multiples of 4."""

    def __init__(self, in_channels: int, out_channels: int, channels: int):
        super().__init__()
        c = channels
        self.enc1 = nn.Sequential(RangeConv(in_channels, c), RangeConv(c, c))
        self.enc2 = nn.Sequential(RangeConv(c, 2 * c, stride=2), RangeConv(2 * c, 2 * c))
        self.enc3 = nn.Sequential(RangeConv(2 * c, 4 * c, stride=2), RangeConv(4 * c, 4 * c))
        self.dec2 = RangeConv(4 * c + 2 * c, 2 * c)
        self.dec1 = RangeConv(2 * c + c, c)
        self.out = nn.Conv2d(c, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e1 = self.enc1(x)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        up = F.interpolate(e3, size=e2.shape[-2:], mode="bilinear", align_corners=False)
        d2 = self.dec2(torch.cat([up, e2], dim=1))
        up = F.interpolate(d2, size=e1.shape[-2:], mode="bilinear", align_corners=False)
        return self.out(self.dec1(torch.cat([up, e1], dim=1)))


def chamfer_distance(a: torch.Tensor, a_valid: torch.Tensor, b: torch.Tensor, b_valid: torch.Tensor) -> torch.Tensor:
    """Symmetric Chamfer distance of point sets ``a`` ``B x P x 3`` and ``b`` ``B x Q x 3``
    (metres; ``*_valid`` bool masks of the real points) -> ``B`` (square metres): the mean squared
    distance from each valid point of a to its nearest valid point of b, plus the same from b to
    a; 0 where either set is empty."""
    squared = torch.cdist(a.float(), b.float()).square()  # B x P x Q
    far = torch.finfo(squared.dtype).max
    squared = squared.masked_fill(~b_valid[:, None, :], far).masked_fill(~a_valid[:, :, None], far)
    a_to_b = torch.where(a_valid, squared.amin(dim=2), torch.zeros((), device=a.device))
    b_to_a = torch.where(b_valid, squared.amin(dim=1), torch.zeros((), device=a.device))
    count_a, count_b = a_valid.sum(1), b_valid.sum(1)
    both = (count_a > 0) & (count_b > 0)
    distance = a_to_b.sum(1) / count_a.clamp_min(1) + b_to_a.sum(1) / count_b.clamp_min(1)
    return torch.where(both, distance, torch.zeros_like(distance))


def voxelise(points: torch.Tensor, classes: torch.Tensor, grid: geometry.VoxelGrid, num_classes: int) -> torch.Tensor:
    """Labelled points -> one-hot occupancy logits. Points ``B x T x P x 3`` (metres, the grid's
    frame) with classes ``B x T x P`` (int64; 0 free or no point, 1..C-1 occupied) -> ``B x T x C
    x X x Y x Z``: a voxel holding occupied points is the one-hot of its most-voted class (ties
    to the lower id), every other voxel the one-hot of class 0 (free)."""
    b, t, p = classes.shape
    frames, voxels = b * t, grid.num_voxels
    flat, inside = geometry.torch_flat_voxel_index(grid, points.reshape(frames, p, 3))
    occupied = inside & (classes.reshape(frames, p) > 0)
    cell = flat + torch.arange(frames, device=flat.device)[:, None] * voxels
    cell = torch.where(occupied, cell, torch.full_like(cell, frames * voxels))  # the dropped extra cell
    votes = torch.zeros(frames * voxels + 1, num_classes, device=points.device)
    one_hot = F.one_hot(classes.reshape(frames, p).clamp(0, num_classes - 1), num_classes).float()
    votes = votes.index_add(0, cell.reshape(-1), one_hot.reshape(-1, num_classes))[:-1]
    votes[:, 0] = 0.0
    winner = torch.where(
        votes.sum(1) > 0, votes.argmax(1), torch.zeros(votes.shape[0], dtype=torch.long, device=votes.device)
    )
    logits = F.one_hot(winner, num_classes).float().view(b, t, *grid.shape, num_classes)
    return logits.permute(0, 1, 5, 2, 3, 4).contiguous()
