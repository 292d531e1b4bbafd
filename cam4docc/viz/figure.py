"""Matplotlib figures in the manner of the paper's: BEV and 3D views of occupancy over
t = 1..Nf coloured dark to light, red arrows for the motion of moving objects, and the six
camera images of the present frame above them.

Figures are built on ``matplotlib.figure.Figure`` (no pyplot, no GUI backend), so rendering
works headless and in worker processes.
"""

from __future__ import annotations

import dataclasses
import io as _io

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Polygon
from matplotlib.ticker import MaxNLocator

from cam4docc.viz.bev import bev_raster, time_colours, trend_arrows
from cam4docc.viz.scene import CAMERA_LAYOUT, OccupancyLayers

ARROW_COLOUR = "#e41a1c"
GSO_POINT_COLOUR = (0.6, 0.6, 0.6)


@dataclasses.dataclass
class VizConfig:
    """How pictures are drawn. Ranges are half-widths in metres around the ego (the origin)."""

    task: int = 1
    bev_range: float = 51.2  # BEV panels show x, y in [-bev_range, bev_range]
    crop_3d: float = 25.6  # 3D views show x, y in [-crop_3d, crop_3d]
    max_points_3d: int = 6000  # GMO voxel centres per frame in a 3D view (random subsample)
    max_gso_points_3d: int = 12000  # GSO voxel centres in a 3D view
    min_motion: float = 0.3  # metres per frame: slower objects get no arrow
    dpi: int = 100
    cameras: bool = True
    gif: bool = False
    gif_seconds_per_frame: float = 0.7


def time_legend(num_future: int, frame_interval: float, colours: np.ndarray, with_gso: bool) -> list[Patch]:
    handles = [
        Patch(color=colours[i], label=f"t={i + 1} (+{(i + 1) * frame_interval:.1f} s)") for i in range(num_future)
    ]
    if with_gso:
        handles.append(Patch(color=(0.7, 0.7, 0.7), label="GSO"))
    return handles


def ego_outline(forward_xy: np.ndarray, length: float = 4.5, width: float = 1.9) -> np.ndarray:
    """Corners ``4 x 2`` (metres) of the ego vehicle's footprint at the origin, nose first."""
    forward = np.asarray(forward_xy, dtype=np.float64)
    forward = forward / max(np.linalg.norm(forward), 1e-9)
    left = np.array([-forward[1], forward[0]])
    half_l, half_w = length / 2, width / 2
    return np.stack([
        forward * half_l + left * half_w * 0.6,
        forward * half_l - left * half_w * 0.6,
        -forward * half_l - left * half_w,
        -forward * half_l + left * half_w,
    ])


def draw_bev(ax, layers: OccupancyLayers, frames: list[int], colours: np.ndarray, config: VizConfig,
             forward_xy: np.ndarray, title: str) -> None:
    """BEV panel: composite raster of ``frames`` (indices into layers), arrows, ego, axes in metres."""
    grid = layers.grid
    image = bev_raster(layers, frames, colours)
    extent = (grid.lower[0], grid.upper[0], grid.lower[1], grid.upper[1])
    ax.imshow(image, extent=extent, interpolation="nearest", origin="upper")
    arrows = trend_arrows(layers, frames, config.min_motion)
    if len(arrows):
        ax.quiver(arrows[:, 0], arrows[:, 1], arrows[:, 2], arrows[:, 3], color=ARROW_COLOUR,
                  angles="xy", scale_units="xy", scale=1.0, width=0.006, headwidth=3.5, headlength=4,
                  headaxislength=3.5, zorder=3)
    ax.add_patch(Polygon(ego_outline(forward_xy), closed=True, color="black", zorder=4))
    ax.set_xlim(max(-config.bev_range, grid.lower[0]), min(config.bev_range, grid.upper[0]))
    ax.set_ylim(max(-config.bev_range, grid.lower[1]), min(config.bev_range, grid.upper[1]))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=11)


def draw_3d(ax, layers: OccupancyLayers, frames: list[int], colours: np.ndarray, config: VizConfig,
            title: str, seed: int = 0) -> None:
    """3D panel: a random subsample of voxel centres within ``crop_3d`` of the ego, GMO
    coloured by t (earliest drawn last, on top), GSO as small grey points."""
    grid = layers.grid
    rng = np.random.default_rng(seed)
    crop = config.crop_3d

    def cropped(flat: np.ndarray, limit: int) -> np.ndarray:  # centres N x 3 within the crop
        centres = grid.flat_to_centre(flat) if len(flat) else np.zeros((0, 3))
        centres = centres[(np.abs(centres[:, 0]) < crop) & (np.abs(centres[:, 1]) < crop)]
        if len(centres) > limit:
            centres = centres[rng.choice(len(centres), limit, replace=False)]
        return centres

    gso = [layers.gso[t] for t in frames if len(layers.gso[t])]
    if gso:
        points = cropped(np.unique(np.concatenate(gso)), config.max_gso_points_3d)
        ax.scatter(points[:, 0], points[:, 1], points[:, 2], s=0.3, c=[GSO_POINT_COLOUR], depthshade=False,
                   alpha=0.5, linewidths=0)
    # One point per voxel, in the colour of the earliest frame that occupies it (as in the BEV),
    # all in one collection so matplotlib depth-sorts the points rather than whole frames.
    flat = np.concatenate([layers.gmo[t] for t in frames]) if frames else np.zeros(0, np.int64)
    frame_of = np.repeat(np.arange(len(frames)), [len(layers.gmo[t]) for t in frames])
    flat, first = np.unique(flat, return_index=True)
    frame_of = frame_of[first]
    if len(flat):
        centres = grid.flat_to_centre(flat)
        inside = np.flatnonzero((np.abs(centres[:, 0]) < crop) & (np.abs(centres[:, 1]) < crop))
        limit = config.max_points_3d * max(len(frames), 1)
        if len(inside) > limit:
            inside = np.sort(rng.choice(inside, limit, replace=False))
        ax.scatter(centres[inside, 0], centres[inside, 1], centres[inside, 2], s=1.5,
                   c=np.asarray(colours)[frame_of[inside]], depthshade=False, linewidths=0)
    ax.scatter([0.0], [0.0], [0.0], s=25, c="black", marker="^")
    ax.set_xlim(max(-crop, grid.lower[0]), min(crop, grid.upper[0]))
    ax.set_ylim(max(-crop, grid.lower[1]), min(crop, grid.upper[1]))
    ax.set_zlim(grid.lower[2], grid.upper[2])
    ax.set_box_aspect((2 * crop, 2 * crop, 2.0 * (grid.upper[2] - grid.lower[2])), zoom=1.25)
    ax.view_init(elev=38, azim=-110)
    ax.set_xlabel("x (m)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.set_zlabel("z (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.zaxis.set_major_locator(MaxNLocator(3))
    ax.set_title(title, fontsize=11)


def draw_cameras(figure: Figure, grid_spec, images: dict[str, np.ndarray], row0: int) -> None:
    """The six cameras in two rows (front-left, front, front-right / back-left, back, back-right)."""
    for r, row in enumerate(CAMERA_LAYOUT):
        for c, channel in enumerate(row):
            ax = figure.add_subplot(grid_spec[row0 + r, 2 * c:2 * c + 2])
            ax.set_axis_off()
            if channel in images:
                ax.imshow(images[channel])
                ax.set_title(channel, fontsize=9)
            else:
                ax.set_title(f"{channel} (none)", fontsize=9, color="grey")


def sequence_figure(
    gt: OccupancyLayers,
    pred: OccupancyLayers | None,
    images: dict[str, np.ndarray],
    config: VizConfig,
    frame_interval: float,
    forward_xy: np.ndarray,
    title: str,
) -> Figure:
    """The figure of one sequence: cameras (t = 0) on top, then BEV of ground truth and
    forecast for t = 1..Nf side by side, then their 3D views. Without a forecast the ground
    truth's BEV and 3D view share a row."""
    frames = list(range(1, gt.num_frames))
    colours = time_colours(len(frames))
    camera_rows = 2 if images else 0
    layers = [gt] + ([pred] if pred is not None else [])
    rows = camera_rows + (2 if pred is not None else 1)
    # inches: a camera spans a third of the 15-inch width at 16:9; BEV and 3D rows near square
    heights = [2.5] * camera_rows + ([7.0, 5.2] if pred is not None else [7.0])
    total = sum(heights) + 1.0
    figure = Figure(figsize=(15, total), dpi=config.dpi)
    FigureCanvasAgg(figure)
    spec = figure.add_gridspec(rows, 6, height_ratios=heights, hspace=0.3, wspace=0.4,
                               top=1 - 0.8 / total, bottom=0.6 / total, left=0.05, right=0.97)
    if images:
        draw_cameras(figure, spec, images, 0)
    with_gso = any(len(g) for layer in layers for g in layer.gso)
    for i, layer in enumerate(layers):
        label = layer.name + (" (GSO: context)" if layer.gso_is_context else "")
        if pred is not None:
            bev_ax = figure.add_subplot(spec[camera_rows, 3 * i:3 * i + 3])
            ax3d = figure.add_subplot(spec[camera_rows + 1, 3 * i:3 * i + 3], projection="3d")
        else:
            bev_ax = figure.add_subplot(spec[camera_rows, 0:3])
            ax3d = figure.add_subplot(spec[camera_rows, 3:6], projection="3d")
        draw_bev(bev_ax, layer, frames, colours, config, forward_xy, f"{label}: BEV, t = 1..{len(frames)}")
        crop = min(config.crop_3d, *np.abs(layer.grid.lower[:2]), *np.abs(layer.grid.upper[:2]))
        draw_3d(ax3d, layer, frames, colours, config, f"{label}: 3D, |x|, |y| < {crop:g} m")
        if i == 0:
            bev_ax.legend(handles=time_legend(len(frames), frame_interval, colours, with_gso), loc="upper right",
                          fontsize=7, framealpha=0.85)
    figure.suptitle(title, fontsize=13, y=1 - 0.25 / total)
    return figure


def frame_figure(
    gt: OccupancyLayers,
    pred: OccupancyLayers | None,
    t: int,
    front_image: np.ndarray | None,
    config: VizConfig,
    frame_interval: float,
    forward_xy: np.ndarray,
    title: str,
) -> Figure:
    """One animation frame: the front camera at t (when given), then BEV of ground truth
    (and forecast) at output frame t alone, in t's colour of the time map."""
    colours = time_colours(gt.num_frames - 1)
    colour = colours[[max(t - 1, 0)]] if t > 0 else np.array([[0.2, 0.2, 0.2]])
    layers = [gt] + ([pred] if pred is not None else [])
    columns = len(layers) + (1 if front_image is not None else 0)
    figure = Figure(figsize=(5.2 * columns, 5.4), dpi=config.dpi)
    FigureCanvasAgg(figure)
    if front_image is not None:
        ax = figure.add_subplot(1, columns, 1)
        ax.imshow(front_image)
        ax.set_axis_off()
        ax.set_title("CAM_FRONT", fontsize=10)
    for i, layer in enumerate(layers):
        ax = figure.add_subplot(1, columns, columns - len(layers) + i + 1)
        draw_bev(ax, layer, [t], colour, config, forward_xy, layer.name)
    figure.suptitle(f"{title}   t = {t} (+{t * frame_interval:.1f} s)", fontsize=12)
    return figure


def figure_to_array(figure: Figure) -> np.ndarray:
    """uint8 H x W x 3 pixels of a rendered figure."""
    canvas = figure.canvas if isinstance(figure.canvas, FigureCanvasAgg) else FigureCanvasAgg(figure)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def figure_to_png(figure: Figure) -> bytes:
    buffer = _io.BytesIO()
    figure.savefig(buffer, format="png", dpi=figure.dpi, pil_kwargs={"compress_level": 4})
    return buffer.getvalue()
