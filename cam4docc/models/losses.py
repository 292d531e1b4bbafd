"""OCFNet's loss (Eq. 4 of the paper):

    L = 1/(Nf + 1) sum_t (w_occ CE_t + w_flow SmoothL1_t) + w_depth L_depth(t = 0)

CE_t: class-weighted cross-entropy over the voxels of frame t (label 255 ignored); SmoothL1_t: over
the GMO voxels of frame t that have flow (``flow_mask``); L_depth: BEVDepth's depth loss on the
t = 0 LiDAR depth, taken to the feature stride by the nearest point per patch. A frame with no
valid voxel contributes 0 (never NaN)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cam4docc.models.config import LossConfig, ModelConfig


class LossInputError(ValueError):
    """A loss target is missing, misshapen or not finite where it counts."""


def _require(batch: dict, key: str, shape: tuple[int, ...] | None = None) -> torch.Tensor:
    if key not in batch:
        raise LossInputError(f"loss: batch has no {key!r}")
    value = batch[key]
    if shape is not None and tuple(value.shape) != tuple(shape):
        raise LossInputError(f"loss: batch[{key!r}] has shape {tuple(value.shape)}, the outputs need {tuple(shape)}")
    return value


def _per_frame_mean(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``B x T x ...`` values and weights -> ``T``: sum(values) / sum(weights) per frame, 0 where
    a frame has no weight."""
    total = values.transpose(0, 1).flatten(1).sum(1)
    count = weights.transpose(0, 1).flatten(1).sum(1)
    return torch.where(count > 0, total / count.clamp_min(1e-12), torch.zeros_like(total))


def downsample_depth(depth: torch.Tensor, stride: int) -> torch.Tensor:
    """LiDAR depth ``B x N x H x W`` (metres; 0 or non-finite = no point) -> ``B x N x H/s x W/s``:
    the nearest point of each ``s x s`` patch, ``inf`` where the patch has none."""
    batch, cameras, height, width = depth.shape
    depth = torch.where(torch.isfinite(depth) & (depth > 0), depth, torch.full_like(depth, float("inf")))
    patches = depth.reshape(batch, cameras, height // stride, stride, width // stride, stride)
    return patches.amin(dim=(3, 5))


class OCFNetLoss(nn.Module):
    """``loss(outputs, batch) -> {"total", "occupancy", "flow", "depth"}`` (scalar tensors;
    occupancy / flow / depth unweighted, total as Eq. 4). ``depth_bins`` (min, max, step metres)
    must be the model's (``build_loss(model_cfg)`` passes them)."""

    def __init__(self, cfg: LossConfig, depth_bins: tuple[float, float, float] = (2.0, 58.0, 0.5)):
        super().__init__()
        self.cfg = cfg
        self.depth_bins = tuple(float(v) for v in depth_bins)
        self.register_buffer("class_weights", torch.tensor(cfg.class_weights, dtype=torch.float32), persistent=False)

    # ------------------------------------------------------------------ terms
    def occupancy_loss(self, logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """Logits ``B x T x C x X x Y x Z``, labels ``B x T x X x Y x Z`` (int, ``ignore_index``
        ignored) -> ``T`` class-weighted mean cross-entropy per frame."""
        classes = logits.shape[2]
        ignore = self.cfg.ignore_index
        labels = labels.long()
        if bool(((labels != ignore) & ((labels < 0) | (labels >= classes))).any()):
            raise LossInputError(f"loss: labels hold values outside 0..{classes - 1} that are not {ignore}")
        weights = self.class_weights[:classes].to(logits.device)
        per_voxel = F.cross_entropy(
            logits.flatten(0, 1).float(), labels.flatten(0, 1), weight=weights, ignore_index=ignore, reduction="none"
        ).view(labels.shape)
        valid = labels != ignore
        voxel_weight = torch.where(valid, weights[labels.clamp(0, classes - 1)], torch.zeros((), device=logits.device))
        return _per_frame_mean(per_voxel, voxel_weight)

    def flow_loss(self, flow: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Flow ``B x T x 3 x X x Y x Z`` vs target (model-voxel units) on ``mask``
        ``B x T x X x Y x Z`` -> ``T`` smooth-L1 per masked component. Values off the mask are never
        read (even if NaN); a non-finite target on the mask is an error."""
        mask = mask.bool()[:, :, None].expand_as(flow)
        if bool((mask & ~torch.isfinite(target)).any()):
            raise LossInputError("loss: batch['flow'] is not finite on flow_mask voxels")
        difference = torch.where(mask, flow.float() - target.float(), torch.zeros((), device=flow.device))
        per_value = F.smooth_l1_loss(
            difference, torch.zeros_like(difference), reduction="none", beta=self.cfg.flow_beta
        )
        return _per_frame_mean(per_value, mask.float())

    def depth_loss(self, depth_logits: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Depth logits ``B x N x D x h x w`` vs LiDAR depth ``B x N x H x W`` (metres) -> scalar:
        per pixel with a point in range, BEVDepth's BCE summed over bins ("bce") or the
        categorical CE ("ce"), averaged over those pixels."""
        low, high, step = self.depth_bins
        bins = depth_logits.shape[2]
        if bins != int(round((high - low) / step)):
            raise LossInputError(f"loss: depth_logits have {bins} bins, depth_bins {list(self.depth_bins)} give "
                                 f"{int(round((high - low) / step))}: pass the model's depth_bins")
        height, width = depth.shape[-2:]
        h, w = depth_logits.shape[-2:]
        if depth.shape[:2] != depth_logits.shape[:2] or height % h or width % w or height // h != width // w:
            raise LossInputError(
                f"loss: depth {tuple(depth.shape)} does not fit depth_logits {tuple(depth_logits.shape)}"
            )
        nearest = downsample_depth(depth.float(), height // h)
        index = torch.floor((nearest - low) / step)
        valid = torch.isfinite(index) & (index >= 0) & (index < bins)
        index = torch.where(valid, index, torch.zeros_like(index)).long()
        log_p = F.log_softmax(depth_logits.float(), dim=2)
        if self.cfg.depth_loss == "ce":
            per_pixel = -log_p.gather(2, index[:, :, None]).squeeze(2)
        else:
            one_hot = F.one_hot(index, bins).movedim(-1, 2).float()
            log_not_p = torch.log1p(-log_p.exp().clamp(max=1 - 1e-6))
            per_pixel = -(one_hot * log_p + (1 - one_hot) * log_not_p).sum(dim=2)
        per_pixel = torch.where(valid, per_pixel, torch.zeros_like(per_pixel))
        return per_pixel.sum() / valid.sum().clamp_min(1)  # 0 when no pixel has a point in range

    # ------------------------------------------------------------------ total
    def forward(self, outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        logits = outputs["occupancy_logits"]
        b, t, _, nx, ny, nz = logits.shape
        occupancy = self.occupancy_loss(logits, _require(batch, "labels", (b, t, nx, ny, nz)))
        zero = logits.new_zeros(t, dtype=torch.float32)
        if cfg.flow_weight > 0 or "flow" in batch:
            flow = self.flow_loss(
                outputs["flow"],
                _require(batch, "flow", outputs["flow"].shape),
                _require(batch, "flow_mask", (b, t, nx, ny, nz)),
            )
        else:
            flow = zero
        if cfg.depth_weight > 0 or "depth" in batch:
            depth = self.depth_loss(outputs["depth_logits"], _require(batch, "depth"))
        else:
            depth = zero.sum()
        total = (cfg.occupancy_weight * occupancy + cfg.flow_weight * flow).mean() + cfg.depth_weight * depth
        return {"total": total, "occupancy": occupancy.mean(), "flow": flow.mean(), "depth": depth}


def build_loss(cfg: ModelConfig) -> nn.Module:
    """The loss of a model config: the one registered for ``cfg.name`` in ``LOSSES`` (the
    baselines), else ``OCFNetLoss(cfg.loss, depth_bins=cfg.depth_bins)``."""
    from cam4docc.models.registry import LOSSES

    if cfg.name in LOSSES.names():
        return LOSSES.get(cfg.name)(cfg)
    return OCFNetLoss(cfg.loss, cfg.depth_bins)
