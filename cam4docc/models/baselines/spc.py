"""SPC (paper, "Baselines" b; "Baseline setups"): voxelisation of point-cloud prediction.

Stages, each a named sub-module (``cfg.spc``, docs/baselines.md):

1. ``depth`` (SurroundDepth's role): OCFNet's image encoder + depth net, supervised by the
   t = 0 LiDAR depth (OCFNet's depth loss). Pseudo points: the expected depth (softmax over the
   bins . bin centres) at every ``point_stride``-th feature cell, unprojected through the
   intrinsics, ``lidar_from_camera`` and ``present_from_lidar`` into the present LIDAR_TOP frame.
2. ``forecaster`` (PCPNet's role): each input frame's pseudo points as a range image about the
   present LiDAR origin (nearest point per pixel), frames stacked as channels (range / max_range,
   validity), a range-image U-Net -> Nf future range images (range = sigmoid x max_range) and
   validity logits. Trained first with ``forecast_range`` (L1 on the target's valid pixels +
   validity BCE), then ``forecast_chamfer`` (Chamfer distance of the forecast points to the
   target points + validity BCE). Targets: future LiDAR sweeps are not in the batch, so the
   target of frame t is the built labels' occupied model voxels (class > 0) at t, their centres
   seen from the present origin as a range image (nearest centre per pixel, the sweep a LiDAR
   there would see); the Chamfer loss compares up to ``chamfer_points`` random points of each side.
3. ``segmenter`` (Cylinder3D's role): a range-image U-Net labelling every point of each output
   frame (t = 0: the present pseudo points; t >= 1: the forecast points) free / GMO (/ GSO), from
   (range, validity, x, y, z); ``segment`` trains it with cross-entropy on the labels of the
   points' voxels (the batch's model-resolution labels of that frame).
4. Voxelisation: the points of the occupied classes, one-hot into the model grid (most votes
   per voxel); flow is zero.

Only the part of ``cfg.spc.stage`` trains (the others are frozen, eval mode, no gradients); the
previous stage's weights come from ``cfg.spc.init_from``, loaded at the first training forward
(so ``predict`` never needs that file, and a resumed run keeps its own weights).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from cam4docc import geometry
from cam4docc.config import ConfigError
from cam4docc.io import IGNORE
from cam4docc.models.baselines.spc_parts import (
    RangeUNet,
    chamfer_distance,
    points_to_range_image,
    range_image_to_points,
    voxelise,
)
from cam4docc.models.config import ModelConfig
from cam4docc.models.image_encoder import build_image_encoder
from cam4docc.models.lifting import camera_parameters, frustum_pixels_and_depths, full_precision
from cam4docc.models.losses import OCFNetLoss, label_points
from cam4docc.models.ocfnet import check_batch
from cam4docc.models.registry import DEPTH_NETS, LOSSES, MODELS
from cam4docc.models.weights_file import load_weights_file

SEGMENT_INPUTS = 5  # range / max_range, validity, x, y, z / max_range
STAGE_PARTS = {
    "depth": ("image_encoder", "depth_net"),
    "forecast_range": ("forecaster",),
    "forecast_chamfer": ("forecaster",),
    "segment": ("segmenter",),
}


class SPC(nn.Module):
    """``forward(batch) -> outputs``: the CONTRACT's ``occupancy_logits`` ``B x (Nf+1) x C x X' x
    Y' x Z'`` (one-hot, from voxelised segmented points), ``flow`` (zeros) and ``depth_logits``
    ``B x N x D x h x w`` (t = 0), plus the stages' intermediates: ``range_input`` ``B x T_in x
    H_r x W_r`` and ``range_forecast`` ``B x Nf x H_r x W_r`` (metres, 0 = no point),
    ``mask_logits`` ``B x Nf x H_r x W_r``, ``segment_logits`` ``B x (Nf+1) x C x H_r x W_r``,
    ``segment_points`` ``B x (Nf+1) x H_r x W_r x 3`` (metres, present frame) and
    ``segment_valid`` ``B x (Nf+1) x H_r x W_r`` (bool)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg, self.spc = cfg, cfg.spc
        self.grid = cfg.voxel_grid()
        self.image_encoder = build_image_encoder(cfg)
        self.depth_net = DEPTH_NETS.get(cfg.depth_net)(cfg, self.image_encoder.out_channels)
        self.forecaster = RangeUNet(2 * cfg.num_input_frames, 2 * cfg.num_future, self.spc.forecast_channels)
        self.segmenter = RangeUNet(SEGMENT_INPUTS, cfg.num_classes, self.spc.segment_channels)
        pixels, depths = frustum_pixels_and_depths(cfg)
        h, w = cfg.feature_size
        s = self.spc.point_stride
        self.register_buffer("pixels", pixels.view(-1, h, w, 2)[0, ::s, ::s].reshape(-1, 2), persistent=False)
        self.register_buffer("bin_centres", depths.view(-1, h, w)[:, 0, 0].clone(), persistent=False)
        self.register_buffer("initialised", torch.tensor(int(self.spc.init_from is None)))  # int64: DDP broadcasts it
        self.trained = set(STAGE_PARTS[self.spc.stage])
        for name in {p for parts in STAGE_PARTS.values() for p in parts} - self.trained:
            getattr(self, name).requires_grad_(False)

    def train(self, mode: bool = True) -> "SPC":
        """Only the current stage's parts follow ``mode``; the frozen ones stay in eval mode."""
        super().train(mode)
        for name in {p for parts in STAGE_PARTS.values() for p in parts} - self.trained:
            getattr(self, name).eval()
        return self

    # ------------------------------------------------------------------ init_from
    def load_previous_stage(self) -> None:
        """Copy the weights of ``cfg.spc.init_from`` (a cam4docc training checkpoint, or a plain
        state dict of this model) into this model; ConfigError naming the file if it does not fit."""
        path = Path(self.spc.init_from)
        checkpoint = load_weights_file(path, "model.spc.init_from")
        state = checkpoint.get("state_dict", checkpoint)
        if any(key.startswith("model.") for key in state):
            state = {k[len("model."):]: v for k, v in state.items() if k.startswith("model.")}
        state["initialised"] = torch.tensor(1)
        try:
            self.load_state_dict(state)
        except RuntimeError as error:
            raise ConfigError(
                f"model.spc.init_from: {path} is not an SPC checkpoint of this configuration: {error}"
            ) from error

    # ------------------------------------------------------------------ stages
    def _grad(self, part: str):
        return torch.enable_grad() if part in self.trained and self.training else torch.no_grad()

    def pseudo_points(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth stage: -> pseudo points ``B x T_in x (N P) x 3`` (metres, present LIDAR_TOP
        frame; P pixels per camera) and the depth logits ``B x T_in x N x D x h x w``."""
        images = batch["images"]
        b, t, n = images.shape[:3]
        intrinsics = batch["intrinsics"].flatten(0, 2).float()
        lidar_from_camera = batch["lidar_from_camera"].flatten(0, 2).float()
        with self._grad("image_encoder"):
            features = self.image_encoder(images.flatten(0, 2))
            depth_logits, _ = self.depth_net(
                features, camera_parameters(intrinsics, lidar_from_camera, self.cfg.image_size)
            )
        with torch.no_grad(), full_precision(images.device):
            s = self.spc.point_stride
            probabilities = depth_logits.detach().float()[:, :, ::s, ::s].softmax(dim=1)
            expected = (probabilities * self.bin_centres[:, None, None]).sum(1).flatten(1)  # I x P metres
            camera = geometry.torch_unproject(self.pixels, expected, intrinsics)
            lidar = geometry.torch_transform_points(lidar_from_camera, camera).view(b, t, -1, 3)
            present = geometry.torch_transform_points(batch["present_from_lidar"].float(), lidar)
        return present, depth_logits.view(b, t, n, *depth_logits.shape[1:])

    def forecast(self, range_input: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Forecast stage: range images ``B x T_in x H_r x W_r`` (metres) -> future ranges ``B x Nf
        x H_r x W_r`` (metres, before masking) and validity logits ``B x Nf x H_r x W_r``."""
        scale = self.spc.max_range
        x = torch.cat([range_input / scale, (range_input > 0).float()], dim=1)
        with self._grad("forecaster"):
            out = self.forecaster(x).float()  # ranges in float32 also under autocast
        nf = self.cfg.num_future
        return torch.sigmoid(out[:, :nf]) * scale, out[:, nf:]

    def segment(self, ranges: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Segmentation stage: ranges ``B x T x H_r x W_r`` (metres) and valid (bool) -> points
        ``B x T x H_r x W_r x 3`` (metres) and class logits ``B x T x C x H_r x W_r``."""
        ranges = torch.where(valid, ranges, torch.zeros_like(ranges))
        points = range_image_to_points(ranges, tuple(self.spc.fov_degrees))
        scale = self.spc.max_range
        x = torch.cat([(ranges / scale)[:, :, None], valid[:, :, None].float(), points.movedim(-1, 2) / scale], dim=2)
        with self._grad("segmenter"):
            logits = self.segmenter(x.flatten(0, 1).detach())
        return points, logits.view(*ranges.shape[:2], *logits.shape[1:])

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        cfg, spc = self.cfg, self.spc
        check_batch(cfg, batch)
        if self.training and torch.is_grad_enabled() and not bool(self.initialised):
            self.load_previous_stage()
        points, depth_logits = self.pseudo_points(batch)
        b, t = points.shape[:2]
        shape, fov = tuple(spc.range_image), tuple(spc.fov_degrees)
        valid = torch.ones(points.shape[:-1], dtype=torch.bool, device=points.device)
        range_input = points_to_range_image(points.flatten(0, 1), valid.flatten(0, 1), shape, fov, spc.max_range)
        range_input = range_input.view(b, t, *shape)
        range_forecast, mask_logits = self.forecast(range_input)
        with torch.no_grad():
            future_valid = torch.sigmoid(mask_logits) > spc.mask_threshold
        ranges = torch.cat([range_input[:, -1:], range_forecast.detach()], dim=1)
        valid = torch.cat([range_input[:, -1:] > 0, future_valid], dim=1)
        segment_points, segment_logits = self.segment(ranges, valid)
        with torch.no_grad():
            classes = torch.where(valid, segment_logits.argmax(dim=2), torch.zeros_like(valid, dtype=torch.long))
            logits = voxelise(segment_points.flatten(2, 3), classes.flatten(2), self.grid, cfg.num_classes)
        return {
            "occupancy_logits": logits,
            "flow": logits.new_zeros(b, cfg.num_output_frames, 3, *self.grid.shape),
            "depth_logits": depth_logits[:, -1],
            "range_input": range_input,
            "range_forecast": range_forecast,
            "mask_logits": mask_logits,
            "segment_logits": segment_logits,
            "segment_points": segment_points,
            "segment_valid": valid,
        }


def target_points(labels: torch.Tensor, grid: geometry.VoxelGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """The substitute future sweeps: labels ``B x T x X x Y x Z`` (the grid's) -> every voxel
    centre ``X Y Z x 3`` (metres) and occupied ``B x T x (X Y Z)`` (class > 0, not ignored)."""
    nx, ny, nz = grid.shape
    axes = [torch.arange(size, device=labels.device, dtype=torch.float32) for size in (nx, ny, nz)]
    index = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).view(-1, 3)
    centres = index.new_tensor(grid.lower) + (index + 0.5) * grid.voxel_size
    flat = labels.flatten(2)
    return centres, (flat > 0) & (flat != IGNORE)


def random_subset(valid: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Up to ``k`` of the valid points of each row, uniformly at random: valid ``B x P`` (bool)
    -> (chosen valid ``B x min(k, P)`` bool, their indices ``B x min(k, P)`` int64); a row with
    fewer than k valid points keeps all of them (the rest of its picks are invalid)."""
    score = torch.rand(valid.shape, device=valid.device).masked_fill(~valid, -1.0)
    chosen = score.topk(min(k, valid.shape[-1]), dim=-1).indices
    return valid.gather(-1, chosen), chosen


class SPCLoss(nn.Module):
    """``loss(outputs, batch) -> {"total", <stage term>}`` for ``cfg.spc.stage``: ``depth``
    (OCFNet's depth loss), ``range`` (L1 on target-valid pixels, metres) + ``mask`` (validity
    BCE), ``chamfer`` (square metres) + ``mask``, or ``segment`` (class-weighted CE over the
    points, labels from the points' voxels). Frames or batches without targets contribute 0."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg, self.spc = cfg, cfg.spc
        self.grid = cfg.voxel_grid()
        self.terms = OCFNetLoss(cfg.loss, cfg.depth_bins)
        self.register_buffer("class_weights", torch.tensor(cfg.loss.class_weights[: cfg.num_classes]), persistent=False)

    def future_range_targets(self, batch: dict) -> torch.Tensor:
        """The substitute future sweeps as range images ``B x Nf x H_r x W_r`` (metres, 0 = no
        point): the occupied voxel centres of frames 1..Nf seen from the present origin."""
        spc = self.spc
        centres, occupied = target_points(batch["labels"][:, 1:], self.grid)
        b, nf = occupied.shape[:2]
        return points_to_range_image(
            centres.expand(b * nf, -1, -1),
            occupied.flatten(0, 1),
            tuple(spc.range_image),
            tuple(spc.fov_degrees),
            spc.max_range,
        ).view(b, nf, *spc.range_image)

    def mask_and_range(self, outputs: dict, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        has_point = target > 0
        mask = F.binary_cross_entropy_with_logits(outputs["mask_logits"].float(), has_point.float())
        error = (outputs["range_forecast"].float() - target).abs()
        range_l1 = torch.where(has_point, error, torch.zeros_like(error)).sum() / has_point.sum().clamp_min(1)
        return mask, range_l1

    def chamfer(self, outputs: dict, target: torch.Tensor) -> torch.Tensor:
        """Chamfer distance between the forecast points and the target sweep's points (the
        visible centres: the same field of view and range limit as the forecast)."""
        spc = self.spc
        fov = tuple(spc.fov_degrees)
        b, nf = target.shape[:2]
        target_valid, chosen = random_subset((target > 0).flatten(0, 1).flatten(1), spc.chamfer_points)
        target_points_ = range_image_to_points(target, fov).flatten(0, 1).flatten(1, 2)
        target_points_ = target_points_.gather(1, chosen[..., None].expand(-1, -1, 3))
        forecast = range_image_to_points(outputs["range_forecast"].float(), fov).flatten(0, 1).flatten(1, 2)
        forecast_valid = (torch.sigmoid(outputs["mask_logits"].detach()) > spc.mask_threshold).flatten(0, 1).flatten(1)
        forecast_valid, picked = random_subset(forecast_valid, spc.chamfer_points)
        forecast = forecast.gather(1, picked[..., None].expand(-1, -1, 3))
        return chamfer_distance(forecast, forecast_valid, target_points_, target_valid).view(b, nf).mean()

    def segment(self, outputs: dict, batch: dict) -> torch.Tensor:
        logits = outputs["segment_logits"].float()  # B x T x C x H_r x W_r
        points = outputs["segment_points"].flatten(2, 3)
        labels = label_points(points, outputs["segment_valid"].flatten(2), batch["labels"], self.grid)
        labels = labels.view(outputs["segment_valid"].shape)
        classes = logits.shape[2]
        per_point = F.cross_entropy(logits.flatten(0, 1), labels.flatten(0, 1), weight=self.class_weights,
                                    ignore_index=IGNORE, reduction="sum")
        counted = self.class_weights[labels.clamp(0, classes - 1)] * (labels != IGNORE)
        return per_point / counted.sum().clamp_min(1e-12)

    def forward(self, outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
        stage = self.spc.stage
        if stage == "depth":
            depth = self.terms.depth_loss(outputs["depth_logits"], batch["depth"])
            return {"total": depth, "depth": depth}
        if stage == "segment":
            segment = self.segment(outputs, batch)
            return {"total": segment, "segment": segment}
        target = self.future_range_targets(batch)
        mask, range_l1 = self.mask_and_range(outputs, target)
        if stage == "forecast_range":
            return {"total": range_l1 + self.spc.mask_weight * mask, "range": range_l1, "mask": mask}
        chamfer = self.chamfer(outputs, target)
        return {
            "total": chamfer + self.spc.mask_weight * mask,
            "chamfer": chamfer,
            "mask": mask,
            "range": range_l1.detach(),
        }


@MODELS.register("spc")
def _spc(cfg: ModelConfig) -> nn.Module:
    return SPC(cfg)


@LOSSES.register("spc")
def _spc_loss(cfg: ModelConfig) -> nn.Module:
    return SPCLoss(cfg)
