"""Trilinear upsampling of the coarse forecast to the full grid (512 x 512 x 40) at prediction
time, in slabs along x so that peak memory is bounded by the slab, not the volume. The result is
the same as one ``F.interpolate(..., mode="trilinear", align_corners=False)`` (up to float
rounding) and bit-identical for every chunk size."""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F


class UpsampledPrediction(NamedTuple):
    classes: torch.Tensor  # ... x X x Y x Z uint8 (argmax class)
    flow: torch.Tensor | None  # ... x 3 x X x Y x Z float32, the units of the input flow


def _source_positions(out_size: int, in_size: int, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """torch's align_corners=False linear mapping: for each output index, the two input indices
    ``i0, i1`` (int64) and the weight ``lam`` of ``i1`` (float32)."""
    scale = in_size / out_size
    source = ((torch.arange(out_size, device=device, dtype=torch.float64) + 0.5) * scale - 0.5).clamp_min(0)
    i0 = source.floor().long().clamp_max(in_size - 1)
    i1 = (i0 + 1).clamp_max(in_size - 1)
    return i0, i1, (source - i0).float()


def _upsample_slab(volume: torch.Tensor, x0: int, x1: int, full_shape: tuple[int, int, int]) -> torch.Tensor:
    """Output x-slab [x0, x1) of the trilinear upsampling of ``volume`` ``... x C x X' x Y' x Z'``
    -> ``... x (x1 - x0) x C x Y x Z`` float32: bilinear in (y, z) of the source x-slices the slab
    needs, then linear in x with global (chunk-independent) weights."""
    nx, ny, nz = full_shape
    i0, i1, lam = _source_positions(nx, volume.shape[-3], volume.device)
    i0, i1, lam = i0[x0:x1], i1[x0:x1], lam[x0:x1]
    first, last = int(i0.min()), int(i1.max())
    slab = volume[..., first : last + 1, :, :].movedim(-3, -4).float()  # ... x n_src x C x Y' x Z'
    lead = slab.shape[:-3]
    planes = F.interpolate(slab.reshape(-1, *slab.shape[-3:]), size=(ny, nz), mode="bilinear", align_corners=False)
    planes = planes.view(*lead, *planes.shape[-3:])
    lower, upper = planes.index_select(-4, i0 - first), planes.index_select(-4, i1 - first)
    return torch.lerp(lower, upper, lam.view(-1, 1, 1, 1))


def argmax_classes(scores: torch.Tensor, dim: int = -3, implicit_zero: bool = False) -> torch.Tensor:
    """``torch.argmax(scores, dim)`` as uint8 (first maximum wins), by a loop over the few classes:
    torch's CPU argmax over a short middle dimension is ~50 x slower on full grids. With
    ``implicit_zero``, ``scores`` are the logits of classes 1.. minus those of class 0 (which
    then scores 0)."""
    offset = 1 if implicit_zero else 0
    best = torch.zeros_like(scores.select(dim, 0)) if implicit_zero else scores.select(dim, 0)
    classes = torch.zeros(best.shape, dtype=torch.uint8, device=scores.device)
    for index in range(1 - offset, scores.shape[dim]):
        candidate = scores.select(dim, index)
        classes.masked_fill_(candidate > best, index + offset)
        best = torch.maximum(best, candidate)
    return classes


def upsample_to_grid(
    logits: torch.Tensor,
    full_shape: tuple[int, int, int] = (512, 512, 40),
    chunk_size: int = 32,
    flow: torch.Tensor | None = None,
) -> UpsampledPrediction:
    """Coarse logits ``... x C x X' x Y' x Z'`` -> argmax classes ``... x X x Y x Z`` (uint8) on the
    full grid, and, when ``flow`` ``... x 3 x X' x Y' x Z'`` is given, the trilinear flow
    ``... x 3 x X x Y x Z`` (float32, same units as given: model-voxel units from OCFNet).

    Work proceeds in slabs of ``chunk_size`` output x-indices: the float buffers never exceed
    about ``(chunk_size + chunk_size * X' / X + 2) x C x Y x Z`` per leading element."""
    full_shape = tuple(int(v) for v in full_shape)
    if len(full_shape) != 3 or min(full_shape) < 1:
        raise ValueError(f"upsample_to_grid: full_shape must be 3 positive sizes, got {full_shape}")
    if chunk_size < 1:
        raise ValueError(f"upsample_to_grid: chunk_size must be >= 1, got {chunk_size}")
    if logits.dim() < 4:
        raise ValueError(f"upsample_to_grid: logits must be ... x C x X x Y x Z, got {tuple(logits.shape)}")
    if logits.shape[-4] > 256:
        raise ValueError(f"upsample_to_grid: {logits.shape[-4]} classes do not fit uint8")
    if flow is not None and (
        flow.shape[-4] != 3 or flow.shape[:-4] != logits.shape[:-4] or flow.shape[-3:] != logits.shape[-3:]
    ):
        raise ValueError(f"upsample_to_grid: flow {tuple(flow.shape)} does not match logits {tuple(logits.shape)}")
    lead = logits.shape[:-4]
    classes = torch.empty(*lead, *full_shape, dtype=torch.uint8, device=logits.device)
    flow_full = None if flow is None else torch.empty(*lead, 3, *full_shape, dtype=torch.float32, device=flow.device)
    with torch.no_grad():
        # Interpolation is linear, so the argmax of interpolated logits is that of interpolated
        # differences to class 0: one channel less to upsample (half the work for two classes).
        relative = logits[..., 1:, :, :, :] - logits[..., :1, :, :, :]
        for x0 in range(0, full_shape[0], chunk_size):
            x1 = min(x0 + chunk_size, full_shape[0])
            scores = _upsample_slab(relative, x0, x1, full_shape)  # ... x n x (C - 1) x Y x Z
            classes[..., x0:x1, :, :] = argmax_classes(scores, dim=-3, implicit_zero=True)
            del scores
            if flow is not None:
                flow_full[..., x0:x1, :, :] = _upsample_slab(flow, x0, x1, full_shape).transpose(-4, -3)
    return UpsampledPrediction(classes, flow_full)


def sample_upsampled(volume: torch.Tensor, coords: torch.Tensor, full_shape: tuple[int, int, int]) -> torch.Tensor:
    """The trilinear upsampling of ``volume`` ``C x X' x Y' x Z'`` to ``full_shape``, evaluated
    only at the full-grid voxels ``coords`` ``N x 3`` (int64 indices) -> ``C x N`` float32.

    Equals ``upsample_to_grid``'s flow (and ``F.interpolate(..., mode="trilinear",
    align_corners=False)``) at those voxels, at a cost of N instead of X * Y * Z: the sparse
    path of prediction, where only the predicted GMO voxels need a flow vector."""
    if volume.dim() != 4 or coords.dim() != 2 or coords.shape[1] != 3:
        raise ValueError(
            f"sample_upsampled: need C x X x Y x Z and N x 3, got {tuple(volume.shape)}, {tuple(coords.shape)}"
        )
    volume = volume.float()
    coords = coords.to(volume.device).long()
    axes = []
    for axis in range(3):
        i0, i1, lam = _source_positions(int(full_shape[axis]), volume.shape[1 + axis], volume.device)
        c = coords[:, axis]
        axes.append(((i0[c], 1.0 - lam[c]), (i1[c], lam[c])))
    result = torch.zeros(volume.shape[0], coords.shape[0], dtype=torch.float32, device=volume.device)
    for ix, wx in axes[0]:
        for iy, wy in axes[1]:
            for iz, wz in axes[2]:
                result += volume[:, ix, iy, iz] * (wx * wy * wz)
    return result


#: Above this fraction of candidate voxels, ``occupied_classes_sparse`` upsamples the frame in slabs.
DENSE_FRACTION = 0.02


def occupied_classes_sparse(
    logits: torch.Tensor, full_shape: tuple[int, int, int]
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The non-zero classes of ``upsample_to_grid(logits, full_shape).classes``, computed only
    where they can occur. logits ``T x C x X' x Y' x Z'`` -> per t, (flat full-grid indices ``M``
    int64, ascending; classes ``M`` uint8 in 1..C-1).

    Why it is exact: a full-grid score is a convex combination of the 2 x 2 x 2 coarse scores of
    its trilinear stencil, and the stencil of full voxel i lies in coarse cells
    floor(i / f) - 1 .. floor(i / f) + 1. Where every class-minus-class-0 score of those cells
    is <= 0 the voxel is class 0 (free), so only the full voxels of coarse cells next to a
    positive score are evaluated (``sample_upsampled``; equal to the slab path up to float
    rounding at exact ties). A frame whose candidates exceed ``DENSE_FRACTION`` of the grid (a
    model that scores the ground plane as GSO, say) is upsampled in slabs instead: per voxel the
    sparse sampling costs ~30 x a slab's, so beyond that fraction the slabs are faster."""
    if logits.dim() != 5:
        raise ValueError(f"occupied_classes_sparse: logits must be T x C x X x Y x Z, got {tuple(logits.shape)}")
    full_shape = tuple(int(v) for v in full_shape)
    relative = (logits[:, 1:] - logits[:, :1]).float()
    coarse_shape = relative.shape[-3:]
    maybe = F.max_pool3d((relative.amax(1, keepdim=True) > -1e-6).float(), 3, stride=1, padding=1)[:, 0] > 0
    # full voxel i -> its coarse cell, per axis (the same cell rule as any 0-based nearest map)
    cells = [torch.div(torch.arange(n, device=logits.device) * c, n, rounding_mode="floor")
             for n, c in zip(full_shape, coarse_shape)]
    result = []
    for t in range(relative.shape[0]):
        mx = maybe[t].any(2).any(1)[cells[0]]  # x-slabs worth looking at
        xs = torch.nonzero(mx)[:, 0]
        keep = maybe[t][cells[0][xs]][:, cells[1]][:, :, cells[2]]  # nx' x Y x Z
        if int(keep.sum()) > DENSE_FRACTION * keep.shape[1] * keep.shape[2] * full_shape[0]:
            classes = upsample_to_grid(logits[t], full_shape).classes.flatten()
            flat = torch.nonzero(classes)[:, 0]  # ascending
            result.append((flat, classes[flat]))
            continue
        local = torch.nonzero(keep)
        coords = torch.stack([xs[local[:, 0]], local[:, 1], local[:, 2]], dim=1)
        scores = sample_upsampled(relative[t], coords, full_shape)  # (C-1) x M
        classes = argmax_classes(scores, dim=0, implicit_zero=True)
        occupied = classes > 0
        coords, classes = coords[occupied], classes[occupied]
        flat = (coords[:, 0] * full_shape[1] + coords[:, 1]) * full_shape[2] + coords[:, 2]
        order = torch.argsort(flat)
        result.append((flat[order], classes[order]))
    return result
