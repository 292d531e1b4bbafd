"""Bird's-eye-view rasters of occupancy layers, and the motion arrows drawn over them.

Image convention (every raster here): row r, column c show the voxel column
x index = c, y index = Y - 1 - r, i.e. x to the right and y up (forward is up in the
nuScenes LIDAR_TOP frame). One pixel per voxel column.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from cam4docc.geometry import VoxelGrid
from cam4docc.viz.scene import OccupancyLayers

BACKGROUND = np.array([255, 255, 255], np.uint8)
#: GSO is drawn in greys by the height of its top voxel: ground light, tall structures dark.
GSO_GREY_LOW, GSO_GREY_HIGH = 230, 110
GSO_GREY_SPAN = 3.0  # metres above the ground at which GSO reaches the darkest grey
#: The sequential colour map of time: t = 1 dark .. t = Nf light.
TIME_COLORMAP = "viridis"


def time_colours(num_frames: int, low: float = 0.0, high: float = 0.92) -> np.ndarray:
    """RGB colours ``num_frames x 3`` (floats 0..1), dark to light, for t = 1..num_frames."""
    from matplotlib import colormaps

    cmap = colormaps[TIME_COLORMAP]
    positions = np.linspace(low, high, num_frames) if num_frames > 1 else np.array([low])
    return np.asarray(cmap(positions))[:, :3]


def columns(flat: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """Flat voxel indices ``N`` -> flat BEV column indices ``N`` (x * Y + y)."""
    return np.asarray(flat, dtype=np.int64) // grid.shape[2]


def footprint(flat: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """Boolean ``X x Y``: the voxel columns holding at least one of ``flat`` (max over z)."""
    nx, ny, _ = grid.shape
    mask = np.zeros(nx * ny, dtype=bool)
    mask[columns(flat, grid)] = True
    return mask.reshape(nx, ny)


def top_height(flat: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """Int ``X x Y``: z index of the highest of ``flat`` in each column, -1 where none."""
    nx, ny, nz = grid.shape
    height = np.full(nx * ny, -1, dtype=np.int64)
    flat = np.asarray(flat, dtype=np.int64)
    np.maximum.at(height, flat // nz, flat % nz)
    return height.reshape(nx, ny)


def to_image(array_xy: np.ndarray) -> np.ndarray:
    """An ``X x Y (x ...)`` array -> image order ``Y x X (x ...)``, y up (see module doc)."""
    return np.swapaxes(array_xy, 0, 1)[::-1]


def voxel_pixel(grid: VoxelGrid, x_index: int, y_index: int) -> tuple[int, int]:
    """(row, column) of the BEV raster pixel that shows voxel column (x_index, y_index)."""
    return grid.shape[1] - 1 - int(y_index), int(x_index)


def bev_raster(layers: OccupancyLayers, frames: list[int], colours: np.ndarray) -> np.ndarray:
    """Composite BEV image, uint8 ``Y x X x 3`` (one pixel per 0.2 m column).

    GSO of ``frames`` (union) in greys by height beneath; then the GMO footprint of each
    t in ``frames`` in ``colours[i]`` (RGB floats 0..1), the earliest frame on top so a moving
    object leaves a trail that lightens towards its future position.
    """
    grid = layers.grid
    nx, ny, nz = grid.shape
    image = np.broadcast_to(BACKGROUND, (nx, ny, 3)).copy()
    gso = [layers.gso[t] for t in frames if len(layers.gso[t])]
    if gso:
        height = top_height(np.concatenate(gso), grid)
        occupied = height >= 0
        # Grey by height above the ground (the 10th percentile of column tops), over GSO_GREY_SPAN
        # metres: the road stays light, kerbs and buildings darken.
        ground = np.percentile(height[occupied], 10) if occupied.any() else 0
        span = max(GSO_GREY_SPAN / grid.voxel_size, 1.0)
        fraction = np.clip((height[occupied] - ground) / span, 0.0, 1.0)
        grey = np.round(GSO_GREY_LOW + (GSO_GREY_HIGH - GSO_GREY_LOW) * fraction).astype(np.uint8)
        image[occupied] = grey[:, None]
    for i in reversed(range(len(frames))):
        mask = footprint(layers.gmo[frames[i]], grid)
        image[mask] = np.round(np.asarray(colours[i]) * 255).astype(np.uint8)
    return to_image(image)


def instance_groups(layers: OccupancyLayers, t: int) -> np.ndarray:
    """Int ``M_t``: a group id per GMO voxel of frame t (0 = none): the instance id where
    known, else the 8-connected BEV component of the voxel's column."""
    ids = layers.instance[t]
    if ids is not None:
        return np.asarray(ids, dtype=np.int64)
    grid = layers.grid
    labelled, _ = ndimage.label(footprint(layers.gmo[t], grid), structure=np.ones((3, 3), bool))
    return labelled.reshape(-1)[columns(layers.gmo[t], grid)].astype(np.int64)


def motion_arrows(layers: OccupancyLayers, t: int, min_motion: float = 0.3, with_groups: bool = False):
    """The motion of each object from t-1 to t, as float ``K x 4`` rows (tail x, tail y,
    dx, dy) in metres: tail = its centre at t-1 (mean voxel centre + mean backward flow),
    head = its centre at t (mean voxel centre). Objects moving less than ``min_motion``
    metres in BEV, and layers without flow, give no arrow. With ``with_groups`` also returns
    the ``K`` group ids (instance ids, or per-frame BEV components; see ``instance_groups``)."""
    flow = layers.flow[t]
    empty = (np.zeros((0, 4)), np.zeros(0, np.int64))
    if flow is None or len(layers.gmo[t]) == 0:
        return empty if with_groups else empty[0]
    groups = instance_groups(layers, t)
    keep = groups > 0
    groups, centres, flow = groups[keep], layers.grid.flat_to_centre(layers.gmo[t][keep])[:, :2], flow[keep, :2]
    unique, inverse, counts = np.unique(groups, return_inverse=True, return_counts=True)
    mean_centre = np.zeros((len(unique), 2))
    mean_flow = np.zeros((len(unique), 2))
    np.add.at(mean_centre, inverse, centres)
    np.add.at(mean_flow, inverse, flow)
    mean_centre /= np.maximum(counts, 1)[:, None]
    mean_flow /= np.maximum(counts, 1)[:, None]
    moving = np.linalg.norm(mean_flow, axis=1) >= min_motion
    tail = mean_centre[moving] + mean_flow[moving]
    arrows = np.concatenate([tail, -mean_flow[moving]], axis=1)
    return (arrows, unique[moving]) if with_groups else arrows


def trend_arrows(layers: OccupancyLayers, frames: list[int], min_motion: float = 0.3) -> np.ndarray:
    """One arrow per moving object over ``frames``, float ``K x 4`` (tail x, tail y, dx, dy)
    metres: from its centre before the first frame it moves in to its centre at the last.
    Needs instance ids to follow an object across frames; without them (BEV components are
    per frame) it returns the per-frame arrows of ``motion_arrows``."""
    per_frame = [motion_arrows(layers, t, min_motion, with_groups=True) for t in frames]
    if not per_frame:
        return np.zeros((0, 4))
    if any(layers.instance[t] is None for t in frames):
        return np.concatenate([arrows for arrows, _ in per_frame])
    tails, heads = {}, {}
    for arrows, groups in per_frame:  # frames in time order: keep the first tail, the last head
        for arrow, group in zip(arrows, groups.tolist()):
            tails.setdefault(group, arrow[:2])
            heads[group] = arrow[:2] + arrow[2:]
    rows = [np.concatenate([tails[g], heads[g] - tails[g]]) for g in sorted(tails)]
    return np.array(rows).reshape(-1, 4)
