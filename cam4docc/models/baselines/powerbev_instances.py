"""PowerBEV's instance post-processing (``powerbev/utils/instance.py``,
``predict_instance_segmentation``), written for our package: BEV segmentation and backward flow of
frames t = -1..Nf -> consistent instance ids per frame.

At the present frame: centres are the local maxima (max-pooled over k x k cells, k =
round(350 / x extent), 7 for +-50 m) of the GMO probability of frame t = -1 (PowerBEV's choice;
``centres_from_past=False``: of the present frame) above 0.1, at most 100 in row-major order;
each GMO cell of the present joins the centre nearest to where its flow points, ids renumbered
1..n. Each later frame warps the previous frame's ids by its own backward
flow (nearest ``grid_sample``, corners aligned, zeros outside) and keeps them where that frame
is GMO. Frame t = -1 has no instances (zeros). Flow channels: 0 along Y (columns), 1 along X (rows).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from cam4docc import io

CENTRE_THRESHOLD = 0.1
MAX_CENTRES = 100
GMO = 1


def find_centres(probability: torch.Tensor, kernel: int, threshold: float = CENTRE_THRESHOLD) -> torch.Tensor:
    """``H x W`` GMO probability -> ``K x 2`` (row, column) of its local maxima above ``threshold``."""
    scores = torch.where(probability > threshold, probability, torch.full_like(probability, -1.0))[None]
    pooled = F.max_pool2d(scores, kernel_size=kernel, stride=1, padding=(kernel - 1) // 2)
    scores = torch.where(scores == pooled, scores, torch.full_like(scores, -1.0))
    return torch.nonzero(scores[0] > 0)


def group_cells(centres: torch.Tensor, flow: torch.Tensor, foreground: torch.Tensor) -> torch.Tensor:
    """Centres ``K x 2``, flow ``2 x H x W`` (cells), foreground ``H x W`` bool -> ids ``H x W``
    (0 background, else 1..n consecutive): each foreground cell joins the centre nearest to the
    cell moved by its flow."""
    h, w = foreground.shape
    flow = flow * foreground.to(flow.dtype)
    rows = torch.arange(h, dtype=flow.dtype, device=flow.device).view(h, 1).expand(h, w)
    cols = torch.arange(w, dtype=flow.dtype, device=flow.device).view(1, w).expand(h, w)
    targets = torch.stack([rows + flow[1], cols + flow[0]], dim=-1).view(1, h * w, 2)
    distances = torch.norm(centres.to(flow.dtype).view(-1, 1, 2) - targets, dim=-1)
    ids = (torch.argmin(distances, dim=0).view(h, w) + 1) * foreground.long()
    return torch.unique(ids, return_inverse=True)[1]  # consecutive, 0 stays 0 (always the smallest)


def warp_ids(ids: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Ids ``H x W`` of the previous frame read through this frame's backward flow ``2 x H x W``
    (cells): nearest sampling, corners aligned, zeros outside (PowerBEV's ``flow_warp``)."""
    h, w = ids.shape
    rows, cols = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
    identity = torch.stack((cols, rows), dim=0).to(flow.device)
    shift = torch.stack((2.0 * flow[0] / (w - 1), 2.0 * flow[1] / (h - 1)), dim=0)
    grid = (identity + shift).permute(1, 2, 0)[None]
    sampled = F.grid_sample(ids[None, None].float(), grid, mode="nearest", padding_mode="zeros", align_corners=True)
    return sampled[0, 0].int()


def predict_instances(segmentation: torch.Tensor, flow: torch.Tensor, x_extent: float,
                      centres_from_past: bool = True) -> torch.Tensor:
    """``segmentation`` logits ``B x S x 2 x H x W`` and ``flow`` ``B x S x 2 x H x W`` of frames
    t = -1..Nf -> instance ids ``B x S x H x W`` (int64; frame t = -1 all zero). The centres come
    from frame t = -1 (PowerBEV's) or, with ``centres_from_past=False``, from the present."""
    segmentation, flow = segmentation.detach(), flow.detach()
    foreground = segmentation.argmax(dim=2) == GMO  # B x S x H x W
    probability = torch.softmax(segmentation, dim=2)[:, 0 if centres_from_past else 1, GMO]
    kernel = round(350 / x_extent)
    flow = torch.where(flow == io.IGNORE, torch.zeros_like(flow), flow)
    out = torch.zeros(foreground.shape, dtype=torch.long, device=segmentation.device)
    for b in range(segmentation.shape[0]):
        centres = find_centres(probability[b], kernel)[:MAX_CENTRES]
        ids = (group_cells(centres, flow[b, 1], foreground[b, 1]) if len(centres)
               else torch.zeros_like(foreground[b, 1], dtype=torch.long))
        out[b, 1] = ids
        for s in range(2, segmentation.shape[1]):
            ids = warp_ids(ids, flow[b, s]) * foreground[b, s].int()
            out[b, s] = ids
    return out
