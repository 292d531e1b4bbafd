"""OCFNet's loss (Eq. 4 of the paper):

    L = 1/(Nf + 1) sum_t (w_occ CE_t + w_flow SmoothL1_t) + w_depth L_depth(t = 0)

CE_t: class-weighted cross-entropy over the voxels of frame t (label 255 ignored); SmoothL1_t: over
the GMO voxels of frame t that have flow (``flow_mask``); L_depth: BEVDepth's depth loss on the
t = 0 LiDAR depth, taken to the feature stride by the nearest point per patch. With
``model.semantic`` on, ``semantic_weight`` x an image-space class cross-entropy is added (ours, not
the paper's: ``semantic_targets``); with ``lovasz_weight`` > 0, lovasz_weight x the Lovasz-softmax
of each frame is added beside its CE (ours: ``lovasz_softmax``; ``lovasz_frames: present``: of
t = 0 only, added once like the image terms); ``present_weight`` counts CE_0 that many times in
the sum (ours; 1 is Eq. 4). A frame with no valid voxel
contributes 0 (never NaN)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cam4docc import geometry
from cam4docc.io import IGNORE
from cam4docc.models.config import LossConfig, ModelConfig
from cam4docc.models.lifting import cell_centres, full_dtype

#: Metres a LiDAR point is moved further along its camera's z axis before its voxel is looked up
#: (``semantic_targets``): a point lies on an object's surface, so about half of such points fall
#: just outside the object's voxels.
SEMANTIC_PUSH = 0.4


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


def _pooled_mean(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``B x T x ...`` values and weights -> ``1``: sum(values) / sum(weights) over all frames (the
    reference's reduction), 0 without weight."""
    total, count = values.sum().reshape(1), weights.sum().reshape(1)
    return torch.where(count > 0, total / count.clamp_min(1e-12), torch.zeros_like(total))


def downsample_depth(depth: torch.Tensor, stride: int) -> torch.Tensor:
    """LiDAR depth ``B x N x H x W`` (metres; 0 or non-finite = no point) -> ``B x N x H/s x W/s``:
    the nearest point of each ``s x s`` patch, ``inf`` where the patch has none."""
    batch, cameras, height, width = depth.shape
    depth = torch.where(torch.isfinite(depth) & (depth > 0), depth, torch.full_like(depth, float("inf")))
    patches = depth.reshape(batch, cameras, height // stride, stride, width // stride, stride)
    return patches.amin(dim=(3, 5))


def label_points(points: torch.Tensor, valid: torch.Tensor, labels: torch.Tensor, grid: geometry.VoxelGrid,
                 ignore_index: int = IGNORE) -> torch.Tensor:
    """The label of each point's voxel: points ``B x T x P x 3`` (metres, the grid's frame), valid
    ``B x T x P`` and labels ``B x T x X x Y x Z`` (the grid's) -> ``B x T x P`` int64,
    ``ignore_index`` where the point is not valid or outside the grid."""
    flat, inside = geometry.torch_flat_voxel_index(grid, points)
    looked_up = labels.flatten(2).long().gather(2, flat)
    return torch.where(valid & inside, looked_up, torch.full_like(looked_up, ignore_index))


def depth_bin_index(depth: torch.Tensor, depth_bins: tuple[float, float, float],
                    num_bins: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Depths (metres; ``inf`` or NaN = none) -> (the depth bin of each, int64, 0 where none, and
    whether it falls in one of the ``num_bins`` bins of ``depth_bins`` (min, max, step))."""
    low, _, step = depth_bins
    index = torch.floor((depth - low) / step)
    valid = torch.isfinite(index) & (index >= 0) & (index < num_bins)
    return torch.where(valid, index, torch.zeros_like(index)).long(), valid


def semantic_targets(depth: torch.Tensor, intrinsics: torch.Tensor, lidar_from_camera: torch.Tensor,
                     labels: torch.Tensor, grid: geometry.VoxelGrid, stride: int, ignore_index: int) -> torch.Tensor:
    """The class of each feature cell's nearest LiDAR point: ``B x N x h x w`` int64.

    LiDAR depth ``B x N x H x W`` (metres, 0 = no point), intrinsics ``B x N x 3 x 3`` (pixels),
    ``lidar_from_camera`` ``B x N x 4 x 4`` (metres), model-grid labels ``B x X' x Y' x Z'`` of the
    same frame on ``grid``. Each ``stride`` x ``stride`` patch's nearest point is placed on the
    patch's centre ray at its depth + ``SEMANTIC_PUSH``; its voxel's label is the target;
    ``ignore_index`` where the patch has no point or the point leaves the grid."""
    nearest = downsample_depth(depth.float(), stride)  # B x N x h x w, inf = no point
    batch, cameras, h, w = nearest.shape
    distance = nearest.flatten(2)  # B x N x P
    has_point = torch.isfinite(distance)
    camera_points = geometry.torch_unproject(
        cell_centres(h, w, stride, depth.device),
        torch.where(has_point, distance + SEMANTIC_PUSH, torch.zeros_like(distance)), intrinsics.float())
    points = geometry.torch_transform_points(lidar_from_camera.float(), camera_points)  # B x N x P x 3
    target = label_points(points.flatten(1, 2)[:, None], has_point.flatten(1)[:, None], labels[:, None], grid,
                          ignore_index)
    return target.view(batch, cameras, h, w)


def lovasz_grad(foreground_sorted: torch.Tensor) -> torch.Tensor:
    """The Lovasz extension's weights: ``... x P`` 0/1 foreground of elements sorted by descending
    error -> ``... x P``: element i's weight is Delta(S_i) - Delta(S_{i-1}), Delta(S) = 1 - IoU
    when the i first elements S_i are the mispredicted ones (Berman et al. 2018, Alg. 1)."""
    total = foreground_sorted.sum(-1, keepdim=True)
    intersection = total - foreground_sorted.cumsum(-1)
    union = total + (1 - foreground_sorted).cumsum(-1)
    jaccard = 1 - intersection / union  # union >= 1 from the first element on
    return torch.cat([jaccard[..., :1], jaccard[..., 1:] - jaccard[..., :-1]], -1)


def lovasz_softmax(logits: torch.Tensor, labels: torch.Tensor, ignore_index: int = IGNORE) -> torch.Tensor:
    """Lovasz-softmax (Berman, Triki, Blaschko, CVPR 2018) of each output frame: logits
    ``B x T x C x X x Y x Z``, labels ``B x T x X x Y x Z`` (int; ``ignore_index`` ignored) -> ``T``.

    What it optimises: per frame t (the voxels of all B samples pooled, as the dataset-level IoU
    pools them) and class c, the Jaccard loss 1 - IoU_c is a set function of the mispredicted
    voxels; its Lovasz extension, evaluated at the errors e_v = |[y_v = c] - p_v(c)| of the softmax
    p, is a tight convex surrogate of it (equal to 1 - IoU_c of the argmax prediction when the
    probabilities are 0 / 1). The frame's value is its mean over the classes present in the frame's
    labelled voxels (Berman's "present": a frame without GMO scores the other classes only); 0 for
    a frame with no labelled voxel. Unlike the class-weighted voxel CE, its gradient weighs a
    false-positive voxel against the union of predicted and true voxels of the class, so it
    penalises the over-wide GMO blobs the IoU metric counts against. Computed in full precision
    (float32, float64 for float64 logits); an ignored voxel's error is set to 0, which leaves the
    value and every gradient as if it were absent (sorted last, it changes no other weight)."""
    batch, frames, classes = logits.shape[:3]
    labels = labels.long()
    valid = (labels != ignore_index).transpose(0, 1).reshape(frames, 1, -1)  # T x 1 x P
    probabilities = F.softmax(logits.to(full_dtype(logits)), dim=2).transpose(0, 1)  # T x B x C x ...
    probabilities = probabilities.movedim(2, 1).reshape(frames, classes, -1)  # T x C x P
    class_ids = torch.arange(classes, device=logits.device).view(1, classes, 1)
    foreground = ((labels.transpose(0, 1).reshape(frames, 1, -1) == class_ids) & valid).to(probabilities.dtype)
    errors = torch.where(valid, (foreground - probabilities).abs(), torch.zeros((), dtype=probabilities.dtype,
                                                                                  device=logits.device))
    errors_sorted, order = torch.sort(errors, dim=-1, descending=True)
    per_class = (errors_sorted * lovasz_grad(foreground.gather(-1, order))).sum(-1)  # T x C
    present = foreground.sum(-1) > 0
    count = present.sum(-1)
    total = torch.where(present, per_class, torch.zeros_like(per_class)).sum(-1)
    return torch.where(count > 0, total / count.clamp_min(1), torch.zeros_like(total))


class OCFNetLoss(nn.Module):
    """``loss(outputs, batch) -> {"total", "occupancy", "flow", "depth", "semantic"}`` (scalar
    tensors; the terms unweighted, total as Eq. 4 plus the semantic term; with ``lovasz_weight``
    > 0 also "lovasz", the frames' mean Lovasz-softmax (``lovasz_frames: present``: t = 0's), added
    to total; ``present_weight`` weighs t = 0's cross-entropy in total, not in "occupancy"). ``depth_bins`` (min,
    max, step metres) must be the model's, and ``grid`` its voxel grid when it outputs
    ``semantic_logits`` (``build_loss(model_cfg)`` passes both)."""

    def __init__(self, cfg: LossConfig, depth_bins: tuple[float, float, float] = (2.0, 58.0, 0.5),
                 grid: geometry.VoxelGrid | None = None):
        super().__init__()
        self.cfg = cfg
        self.grid = grid
        self.depth_bins = tuple(float(v) for v in depth_bins)
        self._mean = _pooled_mean if cfg.reduction == "pooled" else _per_frame_mean
        self.register_buffer("class_weights", torch.tensor(cfg.class_weights, dtype=torch.float32), persistent=False)

    # ------------------------------------------------------------------ terms
    def occupancy_loss(self, logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """Logits ``B x T x C x X x Y x Z``, labels ``B x T x X x Y x Z`` (int, ``ignore_index``
        ignored) -> ``T`` class-weighted mean cross-entropy per frame (``1``: pooled over the frames
        with ``reduction: pooled``)."""
        classes = logits.shape[2]
        ignore = self.cfg.ignore_index
        labels = labels.long()
        if bool(((labels != ignore) & ((labels < 0) | (labels >= classes))).any()):
            raise LossInputError(f"loss: labels hold values outside 0..{classes - 1} that are not {ignore}")
        dtype = full_dtype(logits)
        weights = self.class_weights[:classes].to(logits.device, dtype)
        per_voxel = F.cross_entropy(
            logits.flatten(0, 1).to(dtype), labels.flatten(0, 1), weight=weights, ignore_index=ignore, reduction="none"
        ).view(labels.shape)
        valid = labels != ignore
        voxel_weight = torch.where(valid, weights[labels.clamp(0, classes - 1)], torch.zeros((), device=logits.device))
        return self._mean(per_voxel, voxel_weight)

    def flow_loss(self, flow: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Flow ``B x T x 3 x X x Y x Z`` vs target (model-voxel units) on ``mask``
        ``B x T x X x Y x Z`` -> ``T`` smooth-L1 per masked component. Values off the mask are never
        read (even if NaN); a non-finite target on the mask is an error."""
        mask = mask.bool()[:, :, None].expand_as(flow)
        if bool((mask & ~torch.isfinite(target)).any()):
            raise LossInputError("loss: batch['flow'] is not finite on flow_mask voxels")
        dtype = full_dtype(flow)
        difference = torch.where(mask, flow.to(dtype) - target.to(dtype), torch.zeros((), device=flow.device))
        per_value = F.smooth_l1_loss(
            difference, torch.zeros_like(difference), reduction="none", beta=self.cfg.flow_beta
        )
        return self._mean(per_value, mask.float())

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
        index, valid = depth_bin_index(downsample_depth(depth.float(), height // h), self.depth_bins, bins)
        log_p = F.log_softmax(depth_logits.float(), dim=2)
        if self.cfg.depth_loss == "ce":
            per_pixel = -log_p.gather(2, index[:, :, None]).squeeze(2)
        else:
            one_hot = F.one_hot(index, bins).movedim(-1, 2).float()
            log_not_p = torch.log1p(-log_p.exp().clamp(max=1 - 1e-6))
            per_pixel = -(one_hot * log_p + (1 - one_hot) * log_not_p).sum(dim=2)
        per_pixel = torch.where(valid, per_pixel, torch.zeros_like(per_pixel))
        return per_pixel.sum() / valid.sum().clamp_min(1)  # 0 when no pixel has a point in range

    def semantic_loss(self, semantic_logits: torch.Tensor, batch: dict) -> torch.Tensor:
        """Class logits ``B x N x C x h x w`` of the t = 0 feature cells vs ``semantic_targets``
        (the t = 0 labels under each cell's nearest LiDAR point) -> scalar class-weighted mean
        cross-entropy (0 when no cell has a target)."""
        if self.grid is None:
            raise LossInputError("loss: semantic_logits need the model grid (build the loss with build_loss(cfg))")
        depth = _require(batch, "depth")
        stride = depth.shape[-1] // semantic_logits.shape[-1]
        target = semantic_targets(depth, _require(batch, "intrinsics")[:, -1], batch["lidar_from_camera"][:, -1],
                                  _require(batch, "labels")[:, 0], self.grid, stride, self.cfg.ignore_index)
        classes = semantic_logits.shape[2]
        weights = self.class_weights[:classes].to(semantic_logits.device)
        per_cell = F.cross_entropy(semantic_logits.flatten(0, 1).float(), target.flatten(0, 1), weight=weights,
                                   ignore_index=self.cfg.ignore_index, reduction="none")
        valid = target != self.cfg.ignore_index
        cell_weight = torch.where(valid, weights[target.clamp(0, classes - 1)], torch.zeros((), device=target.device))
        return per_cell.sum() / cell_weight.sum().clamp_min(1e-12)

    def image_loss(self, outputs: dict, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The t = 0 image terms every model shares: (depth_weight x depth + semantic_weight x
        semantic, {"depth", "semantic"} unweighted); a term of weight 0, or that the model does
        not output, is 0 (and not computed)."""
        cfg = self.cfg
        zero = outputs["occupancy_logits"].new_zeros((), dtype=torch.float32)
        depth = zero
        if cfg.depth_weight > 0:
            depth = self.depth_loss(outputs["depth_logits"], _require(batch, "depth"))
        semantic = zero
        if "semantic_logits" in outputs and cfg.semantic_weight > 0:
            semantic = self.semantic_loss(outputs["semantic_logits"], batch)
        return cfg.depth_weight * depth + cfg.semantic_weight * semantic, {"depth": depth, "semantic": semantic}

    # ------------------------------------------------------------------ total
    @staticmethod
    def with_past_frames(outputs: dict, batch: dict) -> tuple[dict, dict]:
        """The frames before the present (``occupancy_logits_past`` / ``flow_past``, the reference's
        t = -1) put in front of t = 0..Nf, where the batch has their targets (``labels_past``,
        ``flow_past``, ``flow_mask_past``); otherwise the outputs and batch as they are."""
        if "occupancy_logits_past" not in outputs or "labels_past" not in batch:
            return outputs, batch
        outputs = dict(outputs, occupancy_logits=torch.cat([outputs["occupancy_logits_past"],
                                                            outputs["occupancy_logits"]], 1),
                       flow=torch.cat([outputs["flow_past"], outputs["flow"]], 1))
        batch = dict(batch, **{key: torch.cat([batch[f"{key}_past"], batch[key]], 1)
                               for key in ("labels", "flow", "flow_mask") if f"{key}_past" in batch})
        return outputs, batch

    def forward(self, outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        present = cfg.lovasz_weight > 0 and cfg.lovasz_frames == "present"
        if present:  # t = 0 is the first frame before the past frames are put in front
            lovasz_present = lovasz_softmax(outputs["occupancy_logits"][:, :1],
                                            _require(batch, "labels")[:, :1], cfg.ignore_index)
        future = outputs["occupancy_logits"].shape[1]  # t = 0..Nf
        outputs, batch = self.with_past_frames(outputs, batch)
        logits = outputs["occupancy_logits"]
        b, t, _, nx, ny, nz = logits.shape
        labels = _require(batch, "labels", (b, t, nx, ny, nz))
        occupancy = self.occupancy_loss(logits, labels)
        frame_weight = torch.ones_like(occupancy)
        if cfg.present_weight != 1.0:  # per_frame only (LossConfig); t = 0 follows the past frames
            frame_weight[t - future] = cfg.present_weight
        zero = logits.new_zeros(t, dtype=torch.float32)
        lovasz = lovasz_softmax(logits, labels, cfg.ignore_index) if cfg.lovasz_weight > 0 and not present else zero
        if cfg.flow_weight > 0 or "flow" in batch:
            flow = self.flow_loss(
                outputs["flow"],
                _require(batch, "flow", outputs["flow"].shape),
                _require(batch, "flow_mask", (b, t, nx, ny, nz)),
            )
        else:
            flow = zero
        image, terms = self.image_loss(outputs, batch)
        occupancy_term = cfg.occupancy_weight * frame_weight * occupancy
        total = (occupancy_term + cfg.flow_weight * flow + cfg.lovasz_weight * lovasz).mean() + image
        extra = {"lovasz": lovasz.mean()} if cfg.lovasz_weight > 0 else {}
        if present:
            total = total + cfg.lovasz_weight * lovasz_present[0]
            extra = {"lovasz": lovasz_present[0]}
        return {"total": total, "occupancy": occupancy.mean(), "flow": flow.mean(), **terms, **extra}


def build_loss(cfg: ModelConfig) -> nn.Module:
    """The loss of a model config: the one registered for ``cfg.name`` in ``LOSSES`` (the
    baselines), else ``OCFNetLoss(cfg.loss, cfg.depth_bins, cfg.voxel_grid())``."""
    from cam4docc.models.registry import LOSSES

    if cfg.name in LOSSES.names():
        return LOSSES.get(cfg.name)(cfg)
    return OCFNetLoss(cfg.loss, cfg.depth_bins, cfg.voxel_grid())
