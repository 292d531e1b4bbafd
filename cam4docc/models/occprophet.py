"""OccProphet (Chen et al., ICLR 2025, "Pushing Efficiency Frontier of Camera-Only 4D Occupancy
Forecasting with Observer-Forecaster-Refiner Framework"; github JLChen-C/OccProphet), assembled by
name from a ``ModelConfig`` (``name: occprophet``). What it shares with OCFNet is OCFNet's: the
multi-frame lifting (``MultiFrameLifting``: image encoder -> the reference's depth net and
frustum), the reference's pose channels, heads (``MultiScaleHead`` at one scale) and loss
(``OCFNetLoss``). Its own parts: the ResNet-34 trunk with deformable convs and context blocks
(``occprophet_image``), its warp and, per stream, the Observer / Forecaster / Refiner predictor
(``occprophet_voxel``, ``occprophet_attention``). The data contract is OCFNet's
(``cam4docc.models``); it never reads ``voxel_encoder``, ``predictor``, ``decoder`` or ``head``."""

from __future__ import annotations

import torch
from torch import nn

from cam4docc.models.config import ModelConfig
from cam4docc.models.lifting import full_precision
from cam4docc.models.occprophet_image import DeformableConv2d
from cam4docc.models.occprophet_voxel import OccProphetPredictor, occprophet_warp
from cam4docc.models.ocfnet import POSE_CHANNELS, MultiFrameLifting
from cam4docc.models.reference_voxel import MultiScaleHead, reference_poses
from cam4docc.models.registry import MODELS


class OccProphet(MultiFrameLifting, nn.Module):
    """``forward(batch) -> outputs`` (the ``cam4docc.models`` contract; with ``num_past_outputs``
    also ``occupancy_logits_past`` / ``flow_past``). Voxel features per frame ``B x T_in x (c + 6)
    x X' x Y' x Z'`` (lifted, warped, pose channels appended) -> per stream an
    ``OccProphetPredictor`` -> ``B x F x C x X' x Y' x Z'`` -> the head of each frame."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.init_lifting(cfg)
        p = cfg.occprophet
        in_channels = cfg.lifted_channels + (POSE_CHANNELS if cfg.pose_channels else 0)

        def stream() -> OccProphetPredictor:
            return OccProphetPredictor(
                in_channels, cfg.num_input_frames, cfg.num_predicted_frames, p.embed_channels, p.levels,
                p.window_size, p.channels_per_head, p.observer_kernel, p.height_kernel, p.fusion_residual,
                p.generator_kernel, p.unused_generator_attention, cfg.norm_3d)

        self.occupancy_predictor = stream()
        self.flow_predictor = stream() if cfg.separate_flow_stream else None
        frames = cfg.num_predicted_frames
        # its occupancy conv has no bias; ``occupancy_prior`` (ours, off in the full presets) adds one
        self.occupancy_head = MultiScaleHead(frames, p.embed_channels, cfg.num_classes, 1,
                                             out_bias=cfg.occupancy_prior is not None, norm=cfg.norm_3d)
        if cfg.occupancy_prior is not None:
            prior = torch.tensor(cfg.occupancy_prior[: cfg.num_classes], dtype=torch.float32)
            with torch.no_grad():
                self.occupancy_head.out.bias.copy_((prior / prior.sum()).log())
        self.flow_head = MultiScaleHead(frames, p.embed_channels, 3, 1, out_bias=True, norm=cfg.norm_3d)

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        volumes, image_outputs = self.lift_frames(batch)  # warped here unless warp: occprophet
        if cfg.warp == "occprophet" and cfg.warp_past and volumes.shape[1] > 1:
            with full_precision(volumes.device):
                volumes = occprophet_warp(volumes, batch["present_from_lidar"].float(), self.grid)
        if cfg.pose_channels:
            pose = (reference_poses(batch["present_from_lidar"].float(), self.grid)
                    if cfg.pose_encoding == "reference" else batch["relative_pose"])
            pose = pose.to(volumes.dtype)[..., None, None, None]
            volumes = torch.cat([volumes, pose.expand(-1, -1, -1, *volumes.shape[3:])], dim=2)
        occupancy = self.occupancy_predictor(volumes)
        flow = self.flow_predictor(volumes) if self.flow_predictor is not None else occupancy
        occupancy = self.occupancy_head([occupancy.flatten(1, 2)])
        flow = self.flow_head([flow.flatten(1, 2)])
        past = cfg.num_past_outputs
        outputs = {"occupancy_logits": occupancy[:, past:], "flow": flow[:, past:], **image_outputs}
        if past:  # its n_future_frames_plus frames before the present (t = -past..-1)
            outputs.update(occupancy_logits_past=occupancy[:, :past], flow_past=flow[:, :past])
        return outputs

    def uncounted_flops(self, batch_size: int = 1) -> dict[str, int]:
        """``MultiFrameLifting``'s, plus the trunk's deformable convs (torchvision's op, which torch's
        FLOP counter does not see): 2 x out x in x 3 x 3 per output cell (the bilinear sampling
        not counted)."""
        flops = super().uncounted_flops(batch_size)
        cfg = self.cfg
        images = batch_size * cfg.num_input_frames * len(cfg.cameras)
        height, width = cfg.image_size
        deformable = 0
        trunk = self.image_encoder.trunk  # a ResNet's stages (a MobileNet trunk has no deformable convs)
        for stride, stage in zip((8, 16, 32), (getattr(trunk, f"layer{i}", ()) for i in (2, 3, 4))):
            for block in stage:
                if isinstance(getattr(block, "conv2", None), DeformableConv2d):
                    deformable += 2 * block.conv2.weight.numel() * (height // stride) * (width // stride)
        if deformable:
            flops["trunk_deformable_convs"] = images * deformable
        return flops


@MODELS.register("occprophet")
def _occprophet(cfg: ModelConfig) -> nn.Module:
    return OccProphet(cfg)
