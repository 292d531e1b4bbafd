"""Render one sequence to files: the figure PNG, raw BEV PNGs, and optionally a GIF.

This is the Python API behind ``cam4docc viz`` (and what the demo calls)::

    from cam4docc.viz import VizConfig, render_sequence
    files = render_sequence("built/", "scene-0061_0003", "figures/", pred_dir="pred/", config=VizConfig(gif=True))
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cam4docc import io
from cam4docc.io.atomic import atomic_path, atomic_write_bytes
from cam4docc.viz.bev import bev_raster, time_colours
from cam4docc.viz.figure import VizConfig, figure_to_array, figure_to_png, frame_figure, sequence_figure
from cam4docc.viz.scene import (
    OccupancyLayers,
    camera_paths,
    load_camera_images,
    load_ground_truth,
    load_prediction,
)

#: Default forward direction in the LIDAR_TOP frame when no CAM_FRONT calibration is known
#: (nuScenes' LIDAR_TOP has y pointing forward).
DEFAULT_FORWARD = np.array([0.0, 1.0])


def forward_direction(meta: io.SequenceMeta, t: int = 0) -> np.ndarray:
    """Unit (2,) BEV direction the ego faces at output frame t: the optical axis of CAM_FRONT
    in that frame's LIDAR_TOP, else ``DEFAULT_FORWARD``."""
    for frame in meta.frames:
        if frame.t != t:
            continue
        for camera in frame.cameras:
            if camera.channel == "CAM_FRONT":
                axis = np.asarray(camera.lidar_from_camera, dtype=np.float64)[:2, 2]
                if np.linalg.norm(axis) > 1e-6 and np.all(np.isfinite(axis)):
                    return axis / np.linalg.norm(axis)
    return DEFAULT_FORWARD


def write_png(path: Path, image: np.ndarray) -> Path:
    """Write uint8 H x W x 3 pixels as a PNG, atomically."""
    import imageio.v3 as iio

    with atomic_path(path) as tmp:
        iio.imwrite(tmp, image, extension=".png")
    return path


def write_gif(path: Path, frames: list[np.ndarray], seconds_per_frame: float) -> Path:
    """Write an endlessly looping GIF of equally sized uint8 H x W x 3 frames, atomically."""
    import imageio.v3 as iio

    with atomic_path(path) as tmp:
        iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=int(seconds_per_frame * 1000), loop=0)
    return path


def render_sequence(
    gt_root: str | os.PathLike,
    sequence_id: str,
    out_dir: str | os.PathLike,
    pred_dir: str | os.PathLike | None = None,
    config: VizConfig | None = None,
    pred_name: str = "forecast",
) -> dict[str, str]:
    """Render one sequence of a built root (and its forecast, when ``pred_dir`` is given).

    Writes into ``out_dir``: ``<id>_task<k>.png`` (the figure), ``<id>_task<k>_bev_gt.png`` and
    ``_bev_pred.png`` (one pixel per 0.2 m voxel column, t = 1..Nf composite, y up), and with
    ``config.gif`` ``<id>_task<k>.gif`` (t = 0..Nf). Returns kind -> path of what was written.
    """
    config = config or VizConfig()
    out_dir = Path(out_dir)
    index = io.read_index(gt_root)
    meta = io.read_meta(gt_root, sequence_id)
    gt = load_ground_truth(gt_root, sequence_id, config.task)
    pred = load_prediction(pred_dir, sequence_id, gt.grid, pred_name) if pred_dir is not None else None
    if pred is not None and pred.num_frames != gt.num_frames:
        raise io.LabelFormatError(
            f"{io.predictions.prediction_path(pred_dir, sequence_id)}: {pred.num_frames} frames, "
            f"the labels have {gt.num_frames} (t = 0..Nf)"
        )
    images = load_camera_images(camera_paths(gt_root, index, meta, 0)) if config.cameras else {}
    forward = forward_direction(meta)
    stem = f"{sequence_id}_task{config.task}"
    title = f"{meta.scene_name}  {sequence_id}  task {config.task}  ({index.source} {index.version})"
    files: dict[str, str] = {}

    figure = sequence_figure(gt, pred, images, config, index.frame_interval, forward, title)
    path = out_dir / f"{stem}.png"
    atomic_write_bytes(path, figure_to_png(figure))
    files["figure"] = str(path)

    frames = list(range(1, gt.num_frames))
    colours = time_colours(len(frames))
    for kind, layers in (("gt", gt), ("pred", pred)):
        if layers is not None:
            files[f"bev_{kind}"] = str(
                write_png(out_dir / f"{stem}_bev_{kind}.png", bev_raster(layers, frames, colours))
            )

    if config.gif:
        files["gif"] = str(
            write_gif(
                out_dir / f"{stem}.gif",
                animation_frames(gt_root, index, meta, gt, pred, config, forward, title),
                config.gif_seconds_per_frame,
            )
        )
    return files


def animation_frames(
    gt_root: str | os.PathLike,
    index: io.DatasetIndex,
    meta: io.SequenceMeta,
    gt: OccupancyLayers,
    pred: OccupancyLayers | None,
    config: VizConfig,
    forward: np.ndarray,
    title: str,
) -> list[np.ndarray]:
    """uint8 frames of the animation, one per output frame t = 0..Nf: the front camera of
    that key frame (when cameras are on and it has one) beside the BEV at t."""
    fronts: list[np.ndarray | None] = [None] * gt.num_frames
    if config.cameras:
        for t in range(gt.num_frames):
            paths = camera_paths(gt_root, index, meta, t)
            if "CAM_FRONT" in paths:
                fronts[t] = load_camera_images({"CAM_FRONT": paths["CAM_FRONT"]}, max_width=520)["CAM_FRONT"]
        shown = next((image for image in fronts if image is not None), None)
        # Every frame of a GIF must have the same layout: a key frame without CAM_FRONT gets a blank.
        fronts = [image if image is not None or shown is None else np.full_like(shown, 235) for image in fronts]
    frames = []
    for t, front in enumerate(fronts):
        figure = frame_figure(gt, pred, t, front, config, index.frame_interval, forward, title)
        frames.append(figure_to_array(figure))
    return frames
