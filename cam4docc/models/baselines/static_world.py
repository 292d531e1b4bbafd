"""The static-world baseline (paper, "Baselines" a; "Baseline setups": OpenOccupancy-C).

A present-only camera occupancy model in the manner of OpenOccupancy's camera baseline: the
t = 0 images only -> image encoder -> LSS lifting to voxel features -> 3D ResNet-18 encoder ->
3D FPN decoder -> occupancy head. Its present estimate is the forecast of every future step
(the static-world hypothesis), and its flow is zero. The parts are OCFNet's (same widths as
OCFNet's occupancy stream), so the two differ only in how they handle time.

Loss (``StaticWorldLoss``): OCFNet's class-weighted cross-entropy on the t = 0 labels only
(the model estimates the present; the copies carry no new information) plus the depth loss;
there is no flow term.
"""

from __future__ import annotations

import torch
from torch import nn

from cam4docc.models.config import ModelConfig
from cam4docc.models.decoder import FPNDecoder3d, FrameHead
from cam4docc.models.losses import OCFNetLoss
from cam4docc.models.ocfnet import MultiFrameLifting, check_batch
from cam4docc.models.registry import LOSSES, MODELS
from cam4docc.models.voxel_encoder import ResNet18Encoder3d


class StaticWorldModel(MultiFrameLifting, nn.Module):
    """``forward(batch) -> outputs`` (the ``cam4docc.models`` contract). Only the t = 0 frame
    of ``images`` / ``intrinsics`` / ``lidar_from_camera`` is read; ``occupancy_logits``
    ``B x (Nf+1) x C x X' x Y' x Z'`` holds the same present logits at every step, ``flow``
    ``B x (Nf+1) x 3 x X' x Y' x Z'`` is zero, ``depth_logits`` ``B x N x D x h x w``."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.init_lifting(cfg)
        channels = tuple(cfg.num_input_frames * c for c in cfg.voxel_channels_per_frame)
        self.voxel_encoder = ResNet18Encoder3d(
            cfg.lifted_channels, channels, tuple(cfg.voxel_encoder_strides), norm=cfg.norm_3d
        )
        decoded = cfg.num_output_frames * cfg.decoder_channels_per_frame
        self.decoder = FPNDecoder3d(channels, decoded, norm=cfg.norm_3d)
        self.occupancy_head = FrameHead(1, decoded, cfg.num_classes, cfg.norm_3d)
        if cfg.occupancy_prior is not None:
            prior = torch.tensor(cfg.occupancy_prior[: cfg.num_classes], dtype=torch.float32)
            with torch.no_grad():
                self.occupancy_head.out.bias.copy_((prior / prior.sum()).log())

    def present_logits(self, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """t = 0 logits ``B x C x X' x Y' x Z'`` and the image outputs (``depth_logits``
        ``B x N x D x h x w``, ``semantic_logits`` with ``cfg.semantic`` on)."""
        images = batch["images"][:, -1]  # t = 0: B x N x 3 x H x W
        batch_size, cameras = images.shape[:2]
        features = self.image_encoder(images.flatten(0, 1))
        volumes, image_outputs = self.lifting(
            features, batch["intrinsics"][:, -1].flatten(0, 1), batch["lidar_from_camera"][:, -1].flatten(0, 1),
            batch_size,
        )
        logits = self.occupancy_head(self.decoder(self.voxel_encoder(volumes)))[:, 0]
        return logits, {key: value.view(batch_size, cameras, *value.shape[1:]) for key, value in image_outputs.items()}

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        check_batch(self.cfg, batch)
        present, image_outputs = self.present_logits(batch)
        frames = self.cfg.num_output_frames
        logits = present[:, None].expand(-1, frames, *present.shape[1:])
        flow = present.new_zeros(present.shape[0], frames, 3, *present.shape[2:])
        return {"occupancy_logits": logits, "flow": flow, **image_outputs}

    def uncounted_flops(self, batch_size: int = 1) -> dict[str, int]:
        """Analytic FLOPs torch's counter skips (lifting of the t = 0 images only)."""
        return self.lifting.analytic_flops(batch_size * len(self.cfg.cameras))


class StaticWorldLoss(nn.Module):
    """``loss(outputs, batch) -> {"total", "occupancy", "flow", "depth", "semantic"}``: OCFNet's loss terms
    on the t = 0 frame only, without flow (``flow`` is reported as 0)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.terms = OCFNetLoss(cfg.loss, cfg.depth_bins, cfg.voxel_grid())

    def forward(self, outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
        cfg = self.terms.cfg
        labels = batch["labels"][:, :1]
        occupancy = self.terms.occupancy_loss(outputs["occupancy_logits"][:, :1], labels).mean()
        image, terms = self.terms.image_loss(outputs, batch)
        total = cfg.occupancy_weight * occupancy + image
        return {"total": total, "occupancy": occupancy, "flow": occupancy.new_zeros(()), **terms}


@MODELS.register("static_world")
def _static_world(cfg: ModelConfig) -> nn.Module:
    return StaticWorldModel(cfg)


@LOSSES.register("static_world")
def _static_world_loss(cfg: ModelConfig) -> nn.Module:
    return StaticWorldLoss(cfg)
