"""BEV-OCFNet (``name: bev_ocfnet``): OCFNet's parts forecasting in BEV in the PowerBEV manner,
lifted to 3D along z. It stood in for PowerBEV-3D before PowerBEV's own network was here
(``powerbev_net``, name ``powerbev``); it stays as the OCFNet-side BEV ablation (docs/baselines.md).

BEV forecast: image encoder -> LSS lifting (OCFNet's parts) -> past volumes warped into the
present frame -> summed over z to BEV features (LSS's BEV pooling) -> 6-DoF pose channels ->
per stream (segmentation, flow) a temporal 2D model: a ResNet-18-style encoder, PowerBEV's
multi-scale residual predictor (time Np + 1 -> Nf + 1), an FPN decoder -> per-frame heads: BEV
segmentation (background + GMO, or background + the eight GMO categories with
``data.gmo_classes=eight``) and 2D backward centripetal flow (x, y). The 2D convs are OCFNet's
3D parts with kernels (3, 3, 1) on a one-voxel-high volume, i.e. exactly 2D convs.

Lifting to 3D (``cfg.bev``): a model voxel is in the height band when its centre lies within
[z_low, z_high]; in the band each GMO class's margin over background is the BEV cell's, outside it
the negated absolute margin: after trilinear upsampling to the full grid no voxel outside the
band's model voxels is GMO, and a column inside a predicted GMO region fills them exactly (at
the region's x, y edges it is shorter, as interpolation mixes in background). GSO is never predicted
(it is scored on GMO only, as the paper does for PowerBEV-3D). The 3D flow is the BEV flow in x, y, and
in z points at the band's centre: the centre of the lifted object column, so it is the 3D
backward centripetal flow of the lifted forecast.

Loss (``BEVOCFNetLoss``): on BEV-projected targets (a BEV cell is GMO if any voxel of its column
is GMO, ignored if every voxel is ignored; its 2D flow is the mean x, y flow of the column's
GMO voxels), mean over t of (w_occ CE_t + w_flow smooth-L1_t), plus w_depth x OCFNet's depth
loss (PowerBEV has none: the preset sets it to 0).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from cam4docc import io
from cam4docc.config import ConfigError
from cam4docc.models.config import ModelConfig
from cam4docc.models.decoder import FPNDecoder3d, FrameHead
from cam4docc.models.lifting import full_precision
from cam4docc.models.losses import OCFNetLoss
from cam4docc.models.ocfnet import POSE_CHANNELS, MultiFrameLifting
from cam4docc.models.prediction import ResidualPredictor
from cam4docc.models.registry import LOSSES, MODELS
from cam4docc.models.voxel_encoder import ResNet18Encoder3d
from cam4docc.tasks import GMO, class_kinds

#: Kernel of every spatial conv of the BEV model: 3 x 3 in x, y; 1 in the singleton z.
BEV_KERNEL = (3, 3, 1)


def gmo_classes_of_model(cfg: ModelConfig) -> int:
    """GMO classes among the model's ``cfg.num_classes`` (1, or 8 categories; ids 1..n)."""
    return class_kinds(cfg.num_classes).count(GMO)


def height_band(cfg: ModelConfig) -> np.ndarray:
    """Bool ``Z'``: the model voxels whose centre lies within [bev.z_low, bev.z_high] (metres).
    ConfigError if none does (the band is thinner than a model voxel). NumPy, so that models
    built on the meta device (FLOP counting) can decide it too."""
    grid = cfg.voxel_grid()
    centres = grid.lower[2] + (np.arange(grid.shape[2], dtype=np.float64) + 0.5) * grid.voxel_size
    band = (centres >= cfg.bev.z_low) & (centres <= cfg.bev.z_high)
    if not band.any():
        raise ConfigError(
            f"model.bev: no model voxel centre (z = {[round(float(c), 3) for c in centres]} m) lies in the "
            f"height band [{cfg.bev.z_low}, {cfg.bev.z_high}]; widen it or use a smaller voxel_factor"
        )
    return band


class BEVEncoder(ResNet18Encoder3d):
    """``B x Cin x X x Y x 1`` -> four scales ``B x C_i x X_i x Y_i x 1``: the 3D ResNet-18 with
    (3, 3, 1) kernels, stage i strided by ``strides[i]`` in x and y."""

    def __init__(self, in_channels: int, channels: tuple[int, ...], strides: tuple[int, ...], norm: str = "batch"):
        super().__init__(in_channels, channels, strides, BEV_KERNEL, norm)


class BEVDecoder(FPNDecoder3d):
    """Scales ``B x b_i x X_i x Y_i x 1`` (finest first) -> ``B x out x X_0 x Y_0 x 1``: the 3D FPN
    with (3, 3, 1) fusing convs."""

    def __init__(self, in_channels: tuple[int, ...], out_channels: int, norm: str = "batch"):
        super().__init__(in_channels, out_channels, BEV_KERNEL, norm)


class BEVStream(nn.Module):
    """PowerBEV's temporal model: ``B x T_in c x X x Y x 1`` -> ``B x (Nf+1) c_dec x X x Y x 1``."""

    def __init__(self, cfg: ModelConfig, in_channels: int):
        super().__init__()
        c = cfg.voxel_channels_per_frame
        encoded = tuple(cfg.num_input_frames * ci for ci in c)
        forecast = tuple(cfg.num_output_frames * ci for ci in c)
        self.encoder = BEVEncoder(in_channels, encoded, tuple(cfg.voxel_encoder_strides), cfg.norm_3d)
        self.predictor = ResidualPredictor(encoded, forecast, tuple(cfg.predictor_blocks), BEV_KERNEL, cfg.norm_3d)
        self.decoder = BEVDecoder(forecast, cfg.num_output_frames * cfg.decoder_channels_per_frame, cfg.norm_3d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.predictor(self.encoder(x)))


def lift_bev(bev_logits: torch.Tensor, bev_flow: torch.Tensor, band: torch.Tensor, num_classes: int,
             band_centre_offset: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """BEV logits ``B x T x (1 + n) x X x Y`` (background, n GMO classes) and flow
    ``B x T x 2 x X x Y`` (model-voxel units) -> 3D ``occupancy_logits`` ``B x T x C x X x Y x Z``
    and ``flow`` ``B x T x 3 x X x Y x Z``.

    ``band`` bool ``Z`` (the height band), ``band_centre_offset`` float ``Z``: band centre minus
    voxel centre, model voxels (the z flow). Free logits are 0, each GMO class's logit its BEV
    margin m over background in the band and -|m| outside it, GSO logits (C = n + 2) -max |m| - 1
    (never the largest)."""
    margins = (bev_logits[:, :, 1:] - bev_logits[:, :, :1])[..., None]  # B x T x n x X x Y x 1
    nz = band.shape[0]
    gmo = torch.where(band, margins, -margins.abs())  # broadcast over z: B x T x n x X x Y x Z
    logits = [torch.zeros_like(gmo[:, :, :1]), gmo]
    gso = num_classes - 1 - gmo.shape[2]
    if gso > 0:
        logits += [(-margins.abs().amax(dim=2, keepdim=True) - 1.0).expand_as(gmo[:, :, :1])] * gso
    occupancy = torch.cat(logits, dim=2)
    z = band_centre_offset.to(bev_flow.dtype).expand(*bev_flow.shape[:2], 1, *bev_flow.shape[3:], nz)
    flow = torch.cat([bev_flow[..., None].expand(-1, -1, -1, -1, -1, nz), z], dim=2)
    return occupancy, flow


class BEVOCFNet(MultiFrameLifting, nn.Module):
    """``forward(batch) -> outputs`` (the ``cam4docc.models`` contract, plus ``bev_logits``
    ``B x (Nf+1) x (1 + n GMO classes) x X' x Y'`` and ``bev_flow`` ``B x (Nf+1) x 2 x X' x Y'`` for the loss)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.init_lifting(cfg)
        band = height_band(cfg)
        centres = np.arange(self.grid.shape[2], dtype=np.float32)  # model-voxel index = position
        self.register_buffer("band", torch.as_tensor(band), persistent=False)
        self.register_buffer("band_centre_offset", torch.as_tensor(centres[band].mean() - centres), persistent=False)
        per_frame = cfg.lifted_channels + (POSE_CHANNELS if cfg.pose_channels else 0)
        in_channels = cfg.num_input_frames * per_frame
        self.segmentation_stream = BEVStream(cfg, in_channels)
        self.flow_stream = BEVStream(cfg, in_channels) if cfg.separate_flow_stream else None
        frames, channels = cfg.num_output_frames, cfg.decoder_channels_per_frame
        bev_classes = 1 + gmo_classes_of_model(cfg)
        self.segmentation_head = FrameHead(frames, channels, bev_classes, cfg.norm_3d)
        self.flow_head = FrameHead(frames, channels, 2, cfg.norm_3d)
        if cfg.occupancy_prior is not None:
            prior = torch.tensor(cfg.occupancy_prior[:bev_classes], dtype=torch.float32)
            with torch.no_grad():
                self.segmentation_head.out.bias.copy_((prior / prior.sum()).log())

    def bev_features(self, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Motion-aware BEV features ``B x T_in (c + 6) x X' x Y' x 1`` and the t = 0 image
        outputs (``depth_logits`` ``B x N x D x h x w``; ``OCFNet.lift_frames``)."""
        volumes, image_outputs = self.lift_frames(batch)
        with full_precision(volumes.device):
            bev = volumes.sum(dim=-1)  # B x T_in x c x X' x Y': LSS's BEV pooling over the column
        if self.cfg.pose_channels:
            pose = batch["relative_pose"].to(bev.dtype)[..., None, None]
            bev = torch.cat([bev, pose.expand(-1, -1, -1, *bev.shape[3:])], dim=2)
        return bev.flatten(1, 2)[..., None], image_outputs

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        x, image_outputs = self.bev_features(batch)
        segmentation = self.segmentation_stream(x)
        flow = self.flow_stream(x) if self.flow_stream is not None else segmentation
        bev_logits = self.segmentation_head(segmentation)[..., 0]  # B x T x (1 + n) x X' x Y'
        bev_flow = self.flow_head(flow)[..., 0]
        occupancy, flow_3d = lift_bev(bev_logits, bev_flow, self.band, self.cfg.num_classes, self.band_centre_offset)
        return {"occupancy_logits": occupancy, "flow": flow_3d, "bev_logits": bev_logits, "bev_flow": bev_flow,
                **image_outputs}

def bev_targets(labels: torch.Tensor, flow: torch.Tensor, flow_mask: torch.Tensor, gmo_classes: int = 1,
                ignore_index: int = io.IGNORE) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """3D targets at model resolution -> BEV targets.

    labels ``B x T x X x Y x Z`` (int: GMO classes 1..``gmo_classes``, ``ignore_index``
    ignored), flow ``B x T x 3 x X x Y x Z`` (model-voxel units), flow_mask ``B x T x X x Y x Z``
    -> BEV labels ``B x T x X x Y`` (the highest GMO class id in the column, ``ignore_index`` if
    every voxel is ignored, else 0), BEV flow ``B x T x 2 x X x Y`` (mean x, y flow over the
    column's masked voxels; 0 elsewhere) and BEV flow mask ``B x T x X x Y``. Flow off the mask
    is never read."""
    is_gmo = (labels >= 1) & (labels <= gmo_classes)
    gmo = torch.where(is_gmo, labels, torch.zeros_like(labels)).amax(dim=-1)
    ignored = (labels == ignore_index).all(dim=-1)
    bev_labels = torch.where((gmo == 0) & ignored, torch.full_like(gmo, ignore_index), gmo)
    mask = flow_mask.bool()
    count = mask.sum(dim=-1)
    planar = torch.where(mask[:, :, None], flow[:, :, :2].float(), torch.zeros((), device=flow.device))
    bev_flow = planar.sum(dim=-1) / count[:, :, None].clamp_min(1)
    return bev_labels.long(), bev_flow, count > 0


class BEVOCFNetLoss(nn.Module):
    """``loss(outputs, batch) -> {"total", "occupancy", "flow", "depth", "semantic"}`` on BEV-projected
    targets (see the module docstring); occupancy is the BEV segmentation CE."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.terms = OCFNetLoss(cfg.loss, cfg.depth_bins, cfg.voxel_grid())
        self.gmo_classes = gmo_classes_of_model(cfg)

    def forward(self, outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
        cfg = self.terms.cfg
        for key in ("labels", "flow", "flow_mask"):
            if key not in batch:
                raise ValueError(f"loss: batch has no {key!r}")
        labels, flow, mask = bev_targets(batch["labels"], batch["flow"], batch["flow_mask"], self.gmo_classes,
                                           cfg.ignore_index)
        occupancy = self.terms.occupancy_loss(outputs["bev_logits"][..., None], labels[..., None])
        flow_term = self.terms.flow_loss(outputs["bev_flow"][..., None], flow[..., None], mask[..., None])
        image, terms = self.terms.image_loss(outputs, batch)
        total = (cfg.occupancy_weight * occupancy + cfg.flow_weight * flow_term).mean() + image
        return {"total": total, "occupancy": occupancy.mean(), "flow": flow_term.mean(), **terms}


@MODELS.register("bev_ocfnet")
def _bev_ocfnet(cfg: ModelConfig) -> nn.Module:
    return BEVOCFNet(cfg)


@LOSSES.register("bev_ocfnet")
def _bev_ocfnet_loss(cfg: ModelConfig) -> nn.Module:
    return BEVOCFNetLoss(cfg)
