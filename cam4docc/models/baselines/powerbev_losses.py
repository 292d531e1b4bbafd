"""PowerBEV's losses (``powerbev/losses.py`` and its training module's ``calculate_loss``), and the
BEV targets they read, derived from our batch.

Segmentation: class-weighted cross-entropy (weights 1 / 2) per cell, frame s multiplied by
0.95^s, the hardest 25 % of each frame's cells averaged (ignored cells count as 0 among them, as
in PowerBEV). Flow: smooth-L1 (beta 1) summed over x, y, discounted likewise, averaged over the
cells with a target. Combined with PowerBEV's learned uncertainty weights u_s, u_f:
``100 / e^u_s L_seg + u_s / 2 + 0.1 / (2 e^u_f) L_flow + u_f / 2``.

Targets from our batch (``bev_targets``): labels and flow are at model resolution in the present
LiDAR frame; each BEV cell (ego frame) reads the model-grid column under its centre (nearest):
GMO if any voxel of the column is GMO, ignored if all are ignored or the centre is off the model
grid; its flow is the mean x, y flow of the column's flow voxels, turned into the ego frame and
BEV cells, channel 0 along Y (the columns) and 1 along X (the rows), as PowerBEV's labels.
Frame t = -1 (PowerBEV's first output) has no labels in our batches: ignored.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cam4docc import io
from cam4docc.models.config import ModelConfig

SEGMENTATION_SCALE = 100.0  # PowerBEV's calculate_loss constants
FLOW_SCALE = 0.1


def segmentation_loss(logits: torch.Tensor, target: torch.Tensor, class_weights: torch.Tensor, top_k_ratio: float,
                      discount: float, ignore_index: int = io.IGNORE) -> torch.Tensor:
    """``logits`` ``B x S x C x H x W``, ``target`` ``B x S x 1 x H x W`` (long) -> scalar."""
    b, s, c, h, w = logits.shape
    loss = F.cross_entropy(logits.reshape(b * s, c, h, w), target.reshape(b * s, h, w), ignore_index=ignore_index,
                           reduction="none", weight=class_weights.to(logits.device))
    weights = discount ** torch.arange(s, device=loss.device, dtype=loss.dtype)
    loss = (loss.view(b, s, h, w) * weights.view(1, s, 1, 1)).view(b, s, -1)
    if top_k_ratio < 1:
        loss = torch.sort(loss, dim=2, descending=True)[0][:, :, : int(top_k_ratio * loss.shape[2])]
    return loss.mean()


def flow_loss(prediction: torch.Tensor, target: torch.Tensor, discount: float,
              ignore_index: int = io.IGNORE) -> torch.Tensor:
    """``prediction``, ``target`` ``B x S x 2 x H x W`` (cells; ``ignore_index`` where none) -> scalar."""
    mask = target[:, :, :1] != ignore_index
    if not bool(mask.any()):
        return prediction.new_zeros(())  # (a constant: PowerBEV returns 0 without a graph too)
    loss = F.smooth_l1_loss(prediction, target, reduction="none").sum(dim=-3, keepdim=True)
    s = loss.shape[1]
    loss = loss * (discount ** torch.arange(s, device=loss.device, dtype=loss.dtype)).view(1, s, 1, 1, 1)
    return loss[mask].mean()


def powerbev_loss_terms(outputs: dict, segmentation: torch.Tensor, flow: torch.Tensor, cfg: ModelConfig) -> dict:
    """PowerBEV's weighted terms (``calculate_loss``) and their sum ``total``; ``outputs`` holds
    ``bev_segmentation``, ``bev_flow`` and ``uncertainty`` (u_s, u_f)."""
    p = cfg.powerbev
    u_seg, u_flow = outputs["uncertainty"][0], outputs["uncertainty"][1]
    weights = torch.tensor(p.class_weights, dtype=torch.float32)
    seg = segmentation_loss(outputs["bev_segmentation"], segmentation, weights, p.top_k_ratio, p.future_discount)
    flo = flow_loss(outputs["bev_flow"], flow, p.future_discount)
    terms = {"segmentation": SEGMENTATION_SCALE / torch.exp(u_seg) * seg, "segmentation_uncertainty": 0.5 * u_seg,
             "instance_flow": FLOW_SCALE / (2 * torch.exp(u_flow)) * flo, "flow_uncertainty": 0.5 * u_flow}
    terms["total"] = sum(terms.values())
    return terms


def bev_cell_columns(cfg: ModelConfig, ego_from_lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For each BEV cell (``X x Y``, ego frame) the flat model-grid column index under its centre
    (``X' x Y'`` flattened) and whether that centre is on the model grid."""
    from cam4docc.models.baselines.powerbev_net import bev_bounds, bev_shape

    bounds = bev_bounds(cfg).double()
    nx, ny = bev_shape(cfg)
    xs = bounds[0, 0] + (torch.arange(nx, dtype=torch.float64) + 0.5) * bounds[0, 2]
    ys = bounds[1, 0] + (torch.arange(ny, dtype=torch.float64) + 0.5) * bounds[1, 2]
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    centres = torch.stack([gx, gy, torch.zeros_like(gx), torch.ones_like(gx)], -1)
    lidar = centres @ torch.linalg.inv(ego_from_lidar.double()).T
    grid = cfg.voxel_grid()
    index = torch.floor((lidar[..., :2] - torch.tensor(grid.lower[:2])) / grid.voxel_size).long()
    shape = torch.tensor(grid.shape[:2])
    inside = ((index >= 0) & (index < shape)).all(-1)
    flat = torch.where(inside, index[..., 0] * grid.shape[1] + index[..., 1], torch.zeros_like(index[..., 0]))
    return flat, inside


def bev_targets(batch: dict, cfg: ModelConfig, ego_from_lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Our batch's ``labels`` ``B x (Nf+1) x X' x Y' x Z'``, ``flow`` (model voxels) and
    ``flow_mask`` -> PowerBEV's targets for its Nf + 2 frames: segmentation ``B x S x 1 x X x Y``
    (long, 255 ignored) and flow ``B x S x 2 x X x Y`` (BEV cells, 255 where none); see the module
    docstring."""
    labels, flow, mask = batch["labels"], batch["flow"].float(), batch["flow_mask"].bool()
    b, frames = labels.shape[:2]
    flat, inside = (v.to(labels.device) for v in bev_cell_columns(cfg, ego_from_lidar))
    nx, ny = flat.shape
    gmo = (labels == io.GMO).any(-1).flatten(2)[..., flat.flatten()]  # B x T x XY
    ignored = (labels == io.IGNORE).all(-1).flatten(2)[..., flat.flatten()] | ~inside.flatten()
    seg = torch.where(ignored & ~gmo, io.IGNORE, gmo.long())
    count = mask.sum(-1)
    planar = torch.where(mask[:, :, None], flow[:, :, :2], 0.0).sum(-1) / count[:, :, None].clamp_min(1)
    planar = planar.flatten(3)[..., flat.flatten()] * cfg.voxel_grid().voxel_size  # metres, LiDAR frame
    rotation = ego_from_lidar[:2, :2].to(planar)
    planar = torch.einsum("ij,btjn->btin", rotation, planar)
    step = torch.tensor([cfg.powerbev.x_bound[2], cfg.powerbev.y_bound[2]], dtype=planar.dtype, device=planar.device)
    planar = (planar / step.view(1, 1, 2, 1)).flip(2)  # PowerBEV's channels: along Y (columns), then X (rows)
    has_flow = (count.flatten(2)[..., flat.flatten()] > 0) & inside.flatten()
    planar = torch.where(has_flow[:, :, None], planar, float(io.IGNORE))
    seg_all = torch.full((b, frames + 1, 1, nx * ny), io.IGNORE, dtype=torch.long, device=labels.device)
    flow_all = torch.full((b, frames + 1, 2, nx * ny), float(io.IGNORE), device=labels.device)
    seg_all[:, 1:, 0], flow_all[:, 1:] = seg, planar
    return seg_all.view(b, frames + 1, 1, nx, ny), flow_all.view(b, frames + 1, 2, nx, ny)


class PowerBEVLoss(nn.Module):
    """``loss(outputs, batch) -> {"total", "occupancy", "flow", ...}``: PowerBEV's loss on the BEV
    targets of our batch (``occupancy`` is the weighted segmentation term, ``flow`` the flow's)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        from cam4docc.models.baselines.powerbev_net import ego_from_lidar

        self.cfg = cfg
        self.register_buffer("ego_from_lidar", torch.as_tensor(ego_from_lidar(cfg), dtype=torch.float32),
                             persistent=False)

    def forward(self, outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
        for key in ("labels", "flow", "flow_mask"):
            if key not in batch:
                raise ValueError(f"loss: batch has no {key!r}")
        if "ego_from_lidar" in batch:  # each sample's present calibration (Lyft's differs per log)
            present = batch["ego_from_lidar"][:, -1].float()
            targets = [bev_targets({key: batch[key][b:b + 1] for key in ("labels", "flow", "flow_mask")}, self.cfg,
                                   present[b]) for b in range(len(present))]
            segmentation, flow = torch.cat([t[0] for t in targets]), torch.cat([t[1] for t in targets])
        else:
            segmentation, flow = bev_targets(batch, self.cfg, self.ego_from_lidar)
        terms = powerbev_loss_terms(outputs, segmentation, flow, self.cfg)
        return {**terms, "occupancy": terms["segmentation"], "flow": terms["instance_flow"]}
