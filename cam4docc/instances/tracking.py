"""3D instance prediction: centres at t = 0, then association over t = 1..Nf by the flow.

The pipeline (supplementary "3D Instance Prediction" of the paper; PowerBEV-style):

1. t = 0: GMO voxels are those with probability >= ``foreground_threshold``. Centres are the
   peaks of the probability mass (moved along the flow by default, see ``centres``), found by
   3D non-maximum suppression; each GMO voxel gets the id of the centre nearest to the point
   it votes for. Ids are 1..K, strongest centre first.
2. t >= 1: the backward centripetal flow of a voxel points at where its instance's centre
   was at t - 1. Each GMO voxel takes the id of the instance whose centre at t - 1 is nearest
   to that point. An instance's centre at t - 1 is the mean of its voxels at t - 1, refined
   (``refine_iterations``) to the mean flow target of the voxels assigned to it, which is
   exact for a perfect flow. An instance with no voxels at t - 1 is not continued (an object
   that is present at t = 0 and then leaves takes no voxels of others); no new ids are made
   after t = 0, as the benchmark has no valid instance that first appears in the future.

Inputs are in voxel units of the grid they live on (full or coarse); ``track_flat`` takes
flow in metres, as stored in built labels and predictions.
"""

from __future__ import annotations

import numpy as np
import torch

from cam4docc.geometry import VoxelGrid
from cam4docc.instances.centres import InstanceConfig, assign_nearest, find_centres
from cam4docc.io.sparse import SparseFrames


def _group_means(points: torch.Tensor, ids: torch.Tensor, num_ids: int) -> torch.Tensor:
    """Mean ``(num_ids + 1) x 3`` of ``points`` (M x 3) per id in ``ids`` (M, 0..num_ids);
    NaN for an id with no points. Row 0 (no instance) is NaN."""
    sums = torch.zeros(num_ids + 1, 3, dtype=torch.float64, device=points.device)
    sums.index_add_(0, ids, points.double())
    counts = torch.bincount(ids, minlength=num_ids + 1).double()
    means = sums / counts[:, None]
    means[0] = float("nan")
    return means.to(points.dtype)


def _check_frame(t: int, coords: torch.Tensor, probability: torch.Tensor, flow: torch.Tensor) -> None:
    m = len(coords)
    if coords.shape != (m, 3) or probability.shape != (m,) or flow.shape != (m, 3):
        raise ValueError(
            f"instances: frame {t}: expected coords M x 3, probability M, flow M x 3; got "
            f"{tuple(coords.shape)}, {tuple(probability.shape)}, {tuple(flow.shape)}"
        )


def track_instances(
    coords: list[torch.Tensor],
    probability: list[torch.Tensor],
    flow: list[torch.Tensor],
    config: InstanceConfig | None = None,
) -> list[torch.Tensor]:
    """Instance ids of candidate voxels over t = 0..Nf (the sparse path).

    Per frame t (lists of length Nf + 1): coords int ``M_t x 3`` voxel indices, probability
    float ``M_t`` GMO probability, flow float ``M_t x 3`` backward centripetal flow in voxel
    units (from the voxel centre to its instance's centre at t - 1). Returns int64 ``M_t`` ids
    per frame (0 = none: below the foreground threshold, or matched to no centre).
    """
    config = config or InstanceConfig()
    if not (len(coords) == len(probability) == len(flow)) or not coords:
        raise ValueError("instances: coords, probability and flow need the same number (>= 1) of frames")
    for t in range(len(coords)):
        _check_frame(t, coords[t], probability[t], flow[t])

    result = []
    num_ids = 0
    track = None  # (num_ids + 1) x 3: each instance's centre at t - 1 (voxel units), NaN if absent
    for t in range(len(coords)):
        position = coords[t].float() + 0.5  # voxel centres in voxel units
        foreground = probability[t] >= config.foreground_threshold
        target = position + flow[t].float()
        ids = torch.zeros(len(position), dtype=torch.long, device=position.device)
        if t == 0:
            votes = target if config.heatmap == "flow" else position
            centres, _ = find_centres(votes[foreground], probability[t][foreground].float(), config)
            num_ids = len(centres)
            ids[foreground] = assign_nearest(votes[foreground], centres, config.max_match_distance) + 1
        else:
            target = target[foreground]
            alive = torch.nonzero(torch.isfinite(track[1:]).all(dim=1)).squeeze(1) + 1
            previous = track[alive]
            assign = assign_nearest(target, previous, config.max_match_distance)
            for _ in range(config.refine_iterations):
                refined = _group_means(target[assign >= 0], assign[assign >= 0] + 1, len(alive))[1:]
                previous = torch.where(torch.isfinite(refined), refined, previous)
                assign = assign_nearest(target, previous, config.max_match_distance)
            if len(alive):
                ids[foreground] = torch.where(assign >= 0, alive[assign.clamp(min=0)], 0)
        track = _group_means(position, ids, num_ids)
        result.append(ids)
    return result


def predict_instances(
    gmo_probability: torch.Tensor, flow: torch.Tensor, config: InstanceConfig | None = None
) -> torch.Tensor:
    """Dense instance ids from a model's forecast (the GMO voxels are gathered, then tracked).

    gmo_probability: float ``B x (Nf+1) x X x Y x Z`` (any grid, e.g. the coarse model grid).
    flow: float ``B x (Nf+1) x 3 x X x Y x Z``, backward centripetal flow in voxel units of
    that grid. Returns int32 ``B x (Nf+1) x X x Y x Z`` instance ids (0 = none), on the
    inputs' device.
    """
    config = config or InstanceConfig()
    if gmo_probability.ndim != 5 or flow.ndim != 6 or flow.shape[2] != 3:
        raise ValueError(
            "instances: expected gmo_probability B x T x X x Y x Z and flow B x T x 3 x X x Y x Z, got "
            f"{tuple(gmo_probability.shape)} and {tuple(flow.shape)}"
        )
    if flow.shape[:2] + flow.shape[3:] != gmo_probability.shape:
        raise ValueError(
            f"instances: flow {tuple(flow.shape)} does not match probability {tuple(gmo_probability.shape)}"
        )
    batch, frames = gmo_probability.shape[:2]
    nx, ny, nz = gmo_probability.shape[2:]
    voxels = nx * ny * nz
    # One pass over the dense block: GMO voxels are few, everything after works on them only.
    probability = gmo_probability.reshape(batch * frames, voxels)
    found = torch.nonzero(probability.reshape(-1) >= config.foreground_threshold).squeeze(1)
    frame_of, voxel = found // voxels, found % voxels
    coords = torch.stack([voxel // (ny * nz), (voxel // nz) % ny, voxel % nz], dim=1)
    values = probability[frame_of, voxel]
    flows = flow.reshape(batch * frames, 3, voxels)[frame_of, :, voxel]
    counts = torch.bincount(frame_of, minlength=batch * frames).tolist()
    coords, values, flows = coords.split(counts), values.split(counts), flows.split(counts)
    ids = []
    for b in range(batch):
        frame_range = slice(b * frames, (b + 1) * frames)
        ids += track_instances(list(coords[frame_range]), list(values[frame_range]), list(flows[frame_range]), config)
    output = torch.zeros(batch * frames * voxels, dtype=torch.int32, device=gmo_probability.device)
    if len(found):
        output[found] = torch.cat(ids).to(torch.int32)
    return output.reshape(gmo_probability.shape)


def track_flat(
    flat_indices: list[np.ndarray],
    flow_metres: list[np.ndarray],
    grid: VoxelGrid,
    probability: list[np.ndarray] | None = None,
    config: InstanceConfig | None = None,
    device: str | torch.device = "cpu",
) -> SparseFrames:
    """Instance ids of stored-format voxels: the sparse path for labels and predictions.

    Per frame t = 0..Nf: flat_indices int ``M_t`` into ``grid``, flow_metres float ``M_t x 3``
    (metres, as built labels and predictions store it), probability float ``M_t`` (default
    1: all given voxels are GMO). Returns SparseFrames over ``grid.shape`` with payload
    ``instance`` (int32, 0 = none).
    """
    coords = [torch.as_tensor(grid.unflatten(f), device=device) for f in flat_indices]
    flows = [torch.as_tensor(np.asarray(f, np.float32) / grid.voxel_size, device=device) for f in flow_metres]
    if probability is None:
        probs = [torch.ones(len(c), device=device) for c in coords]
    else:
        probs = [torch.as_tensor(np.asarray(p, np.float32), device=device) for p in probability]
    ids = track_instances(coords, probs, flows, config)
    frames = [
        (np.asarray(f, np.int64), {"instance": i.cpu().numpy().astype(np.int32)}) for f, i in zip(flat_indices, ids)
    ]
    return SparseFrames.from_frames(grid.shape, frames)


def instances_from_forecast(
    occupancy: np.ndarray,
    flow_metres: np.ndarray,
    grid: VoxelGrid,
    gmo_label: int = 1,
    config: InstanceConfig | None = None,
    device: str | torch.device = "cpu",
) -> np.ndarray:
    """Instance ids of a stored-format forecast (what ``io.write_prediction`` takes).

    occupancy: uint8 ``(Nf+1) x X x Y x Z`` class ids (``gmo_label`` = GMO); flow_metres: float
    ``(Nf+1) x 3 x X x Y x Z`` backward centripetal flow in metres. Returns int32
    ``(Nf+1) x X x Y x Z`` ids (0 = none); every GMO voxel counts as certain.
    """
    occupancy = np.asarray(occupancy)
    if occupancy.ndim != 4 or flow_metres.shape != (occupancy.shape[0], 3) + occupancy.shape[1:]:
        raise ValueError(f"instances: occupancy {occupancy.shape} and flow {flow_metres.shape} do not match")
    flat_occupancy = occupancy.reshape(occupancy.shape[0], -1)
    flat_flow = flow_metres.reshape(occupancy.shape[0], 3, -1)
    flats = [np.flatnonzero(frame == gmo_label) for frame in flat_occupancy]
    flows = [flat_flow[t][:, flat].T for t, flat in enumerate(flats)]
    return track_flat(flats, flows, grid, config=config, device=device).to_dense("instance", np.int32, 0)
