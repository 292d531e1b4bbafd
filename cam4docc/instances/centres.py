"""Instance centres by 3D non-maximum suppression, and voxel-to-centre assignment.

Everything here works on *sparse* point sets in voxel units of whatever grid the caller
uses (full 0.2 m grid or a coarse model grid): a point ``p`` lies in cell ``floor(p)``, and
voxel ``i`` has its centre at ``i + 0.5``. GMO voxels are a tiny fraction of the grid, so the
cost grows with the number of GMO voxels, never with X x Y x Z. Pure torch: the same code runs
on CPU and GPU.

The heatmap whose local maxima are the centres is the GMO probability mass, placed either at
the voxels themselves (``heatmap="probability"``) or moved along the predicted backward
centripetal flow (``heatmap="flow"``, the default): every voxel then votes for where its
instance's centre was at t - 1, so the votes of one instance pile up in one spot whatever its
shape. Raw probabilities of a solid object form a plateau with no single maximum (a
ground-truth mask is 1 everywhere), which is why the flow-moved mass is the default.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import torch


@dataclasses.dataclass
class InstanceConfig:
    """Options of 3D instance prediction (distances in voxels of the grid the inputs use).

    foreground_threshold: a voxel is GMO when its GMO probability is >= this.
    heatmap: ``"flow"`` (probability mass moved along the flow to the centre it points at) or
        ``"probability"`` (probability mass at the voxel itself).
    window: side of the cubic local-maximum window (odd, voxels); the heatmap value of a cell
        is the mass within this window around it.
    min_mass: a centre needs at least this much probability mass within its window
        (1.0 = one certain voxel). The default suits the full 0.2 m grid, where a pedestrian
        has ~100 voxels and stray votes of a noisy flow form small false peaks; lower it on a
        coarse grid (a pedestrian is ~2 voxels at 0.8 m).
    nms_radius: a peak closer than this to a stronger kept peak is suppressed (Fast NMS:
        suppression is decided against every stronger candidate at once).
    max_instances: at most this many centres per sequence (the strongest are kept).
    max_candidates: peaks considered by the radius NMS (the strongest); bounds its cost.
    max_match_distance: a voxel whose flow target is farther than this from every centre gets
        no instance (id 0); ``None`` = no limit.
    refine_iterations: at t >= 1, re-estimate each instance's previous centre as the mean flow
        target of the voxels assigned to it, and reassign, this many times.
    """

    foreground_threshold: float = 0.5
    heatmap: str = "flow"
    window: int = 5
    min_mass: float = 10.0
    nms_radius: float = 3.0
    max_instances: int = 256
    max_candidates: int = 2048
    max_match_distance: float | None = None
    refine_iterations: int = 1

    def __post_init__(self) -> None:
        if self.heatmap not in ("flow", "probability"):
            raise ValueError(f"instances.heatmap: {self.heatmap!r} is not one of ['flow', 'probability']")
        if self.window < 1 or self.window % 2 == 0:
            raise ValueError(f"instances.window: must be a positive odd number of voxels, got {self.window}")
        if self.max_instances < 1 or self.max_candidates < 1:
            raise ValueError("instances.max_instances and instances.max_candidates must be >= 1")
        if self.refine_iterations < 0:
            raise ValueError(f"instances.refine_iterations: must be >= 0, got {self.refine_iterations}")


def _cell_keys(cells: torch.Tensor, extent: int) -> torch.Tensor:
    """Integer cells ``M x 3`` with coordinates in [0, extent) -> unique int64 keys ``M``."""
    return (cells[:, 0] * extent + cells[:, 1]) * extent + cells[:, 2]


def find_centres(
    points: torch.Tensor, weights: torch.Tensor, config: InstanceConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres of the mass ``weights`` placed at ``points``, by 3D non-maximum suppression.

    points: float ``M x 3`` in voxel units (continuous; cell = floor). weights: float ``M``
    (probability mass, >= 0). Returns centres ``K x 3`` (voxel units: the weighted mean of the
    points within the peak's window, so sub-voxel exact for a perfect flow) and their scores
    ``K`` (mass within the window), strongest first, K <= ``config.max_instances``.

    A cell is a peak when its window mass is >= ``min_mass`` and >= the window mass of every
    occupied cell in its window; peaks closer than ``nms_radius`` to a stronger one are dropped.
    """
    device = points.device
    empty = (torch.zeros(0, 3, device=device), torch.zeros(0, device=device))
    # Points beyond 2**18 voxels (a diverged flow) are dropped so that cell keys fit in int64.
    keep = (points.abs() < 2**18).all(dim=1) & (weights > 0)
    points, weights = points[keep].double(), weights[keep].double()
    if len(points) == 0:
        return empty
    half = config.window // 2
    cells = torch.floor(points).long()
    # Shift into a non-negative box with a margin of ``half`` so that neighbour keys never wrap.
    cells = cells - cells.min(dim=0).values + half
    extent = int(cells.max()) + half + 1
    keys, inverse = torch.unique(_cell_keys(cells, extent), return_inverse=True)  # sorted
    mass = torch.zeros(len(keys), dtype=torch.float64, device=device).index_add_(0, inverse, weights)
    moment = torch.zeros(len(keys), 3, dtype=torch.float64, device=device).index_add_(
        0, inverse, points * weights[:, None]
    )
    unique_cells = torch.stack([keys // (extent * extent), (keys // extent) % extent, keys % extent], dim=1)

    offsets = torch.tensor(list(itertools.product(range(-half, half + 1), repeat=3)), device=device)
    neighbour_keys = _cell_keys((unique_cells[:, None, :] + offsets[None]).reshape(-1, 3), extent)
    position = torch.searchsorted(keys, neighbour_keys).clamp_(max=len(keys) - 1)
    found = (keys[position] == neighbour_keys).reshape(len(keys), len(offsets))
    position = position.reshape(len(keys), len(offsets))
    window_mass = torch.where(found, mass[position], 0.0).sum(dim=1)
    neighbour_window_mass = torch.where(found, window_mass[position], -math.inf)
    is_peak = (window_mass >= neighbour_window_mass.max(dim=1).values) & (window_mass >= config.min_mass)

    # The window moments are needed only at the peaks, which are few.
    peak_position, peak_found = position[is_peak], found[is_peak]
    scores = window_mass[is_peak]
    centres = torch.where(peak_found[..., None], moment[peak_position], 0.0).sum(dim=1) / scores[:, None]
    order = torch.argsort(scores, descending=True, stable=True)[: config.max_candidates]
    scores, centres = scores[order], centres[order]
    # Fast NMS: drop a peak if any stronger peak lies within the radius.
    close = torch.cdist(centres, centres) < config.nms_radius
    suppressed = torch.triu(close, diagonal=1).any(dim=0)
    scores, centres = scores[~suppressed][: config.max_instances], centres[~suppressed][: config.max_instances]
    return centres.float(), scores.float()


def assign_nearest(
    points: torch.Tensor, centres: torch.Tensor, max_distance: float | None = None, chunk: int = 65536
) -> torch.Tensor:
    """Index of the nearest centre of each point, -1 where there is none within ``max_distance``.

    points: float ``M x 3``, centres: float ``K x 3`` (same units, e.g. voxels); returns int64
    ``M``. Non-finite points get -1. Computed in chunks of ``chunk`` points to bound memory.
    """
    result = torch.full((len(points),), -1, dtype=torch.long, device=points.device)
    if len(points) == 0 or len(centres) == 0:
        return result
    centres = centres.to(points.dtype)
    for start in range(0, len(points), chunk):
        part = points[start : start + chunk]
        distance = torch.cdist(part, centres)
        best_distance, best = distance.min(dim=1)
        valid = torch.isfinite(best_distance)
        if max_distance is not None:
            valid &= best_distance <= max_distance
        result[start : start + chunk] = torch.where(valid, best, -1)
    return result
