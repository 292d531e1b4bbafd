"""``cam4docc viz --rerun OUT.rrd``: sequences as a Rerun recording (the ``rerun`` extra: rerun-sdk).

Open it with the Rerun viewer (``rerun OUT.rrd``). Per sequence, everything in the present frame's
LIDAR_TOP coordinates (metres, z up): on the time line ``t`` (0..Nf) the ground truth's and each
forecast's GMO and GSO voxels as solid boxes, in the colours of the figures and the HTML viewer
(the same merged surface cubes, ``cam4docc.viz.blocks``), and the motion arrows; fixed in time, the
six cameras of the present frame (pinhole, pose and image), shown in 3D and as images.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Mapping

import numpy as np
from matplotlib.colors import to_rgb

from cam4docc import io
from cam4docc.io.atomic import atomic_path
from cam4docc.viz.bev import time_colours
from cam4docc.viz.blocks import merge_frames
from cam4docc.viz.figure import ARROW_COLOUR
from cam4docc.viz.html import PRESENT_COLOUR, ViewerConfig, arrows_3d, gso_greys
from cam4docc.viz.scene import (
    OccupancyLayers,
    camera_paths,
    load_camera_images,
    load_ground_truth,
    load_prediction,
)


def entity(name: str) -> str:
    """A name as one entity path part (letters, digits, ``-`` and ``_``)."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "_"


def log_layer(rec, path: str, layers: OccupancyLayers, config: ViewerConfig) -> None:
    """Log one layer's GMO and GSO cubes and arrows at every t = 0..Nf under ``path``."""
    import rerun as rr

    grid = layers.grid
    gmo = merge_frames(layers.gmo, grid, config.gmo_budget)
    gso = merge_frames(layers.gso, grid, config.gso_budget)
    greys = gso_greys(gso, grid)
    colours = np.round(np.vstack([PRESENT_COLOUR, time_colours(layers.num_frames - 1)]) * 255).astype(np.uint8)
    arrow_colour = np.round(np.asarray(to_rgb(ARROW_COLOUR)) * 255).astype(np.uint8)
    for t in range(layers.num_frames):
        rec.set_time("t", sequence=t)
        for kind, merged, cube_colours in (("gmo", gmo, colours[[t]]), ("gso", gso, greys[:, None].repeat(3, 1))):
            shown = merged.shown[t]
            rec.log(f"{path}/{kind}", rr.Boxes3D(
                centers=merged.centres(grid)[shown], half_sizes=np.full(3, merged.size * grid.voxel_size / 2),
                colors=cube_colours if kind == "gmo" else cube_colours[shown], fill_mode="solid"))
        if all(flow is not None for flow in layers.flow):
            arrows = np.array(arrows_3d(layers, t, config.min_motion)).reshape(-1, 6)
            rec.log(f"{path}/flow", rr.Arrows3D(origins=arrows[:, :3], vectors=arrows[:, 3:] - arrows[:, :3],
                                                colors=arrow_colour, radii=0.08))


def log_cameras(rec, root: str | os.PathLike, sequence_id: str, path: str, width: int) -> None:
    """Log the present frame's cameras (pose in LIDAR_TOP, pinhole, image) under ``path``, static."""
    import rerun as rr

    index, meta = io.read_index(root), io.read_meta(root, sequence_id)
    present = next((frame for frame in meta.frames if frame.t == 0), None)
    cameras = present.cameras if present else []
    images = load_camera_images(camera_paths(root, index, meta, 0), max_width=width)
    for camera in cameras:
        pose = np.asarray(camera.lidar_from_camera, dtype=np.float64)
        image = images[camera.channel]
        scale = image.shape[1] / camera.width  # the image is shrunk: so is its intrinsic matrix
        intrinsic = np.asarray(camera.intrinsic, dtype=np.float64) * np.array([[scale], [scale], [1.0]])
        rec.log(f"{path}/{camera.channel}", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]), static=True)
        rec.log(f"{path}/{camera.channel}/image", rr.Pinhole(image_from_camera=intrinsic,
                                                             resolution=[image.shape[1], image.shape[0]]),
                rr.Image(image), static=True)


def write_rrd(root: str | os.PathLike, sequence_ids: list[str], out: str | os.PathLike,
              forecasts: Mapping[str, str | os.PathLike] | None = None, config: ViewerConfig | None = None) -> Path:
    """Write the recording of ``sequence_ids`` of a built root (and each forecast, name -> prediction
    folder) to ``out``, atomically. Returns its path."""
    import rerun as rr

    config = config or ViewerConfig()
    rec = rr.RecordingStream("cam4docc", recording_id=f"cam4docc-{'-'.join(sequence_ids)}")
    with atomic_path(out) as tmp:
        rec.save(tmp)
        for sequence_id in sequence_ids:
            base = entity(sequence_id)
            rec.log(base, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            gt = load_ground_truth(root, sequence_id, config.task)
            log_layer(rec, f"{base}/ground_truth", gt, config)
            for name, folder in (forecasts or {}).items():
                log_layer(rec, f"{base}/{entity(name)}", load_prediction(folder, sequence_id, gt.grid, name), config)
            if config.cameras:
                log_cameras(rec, root, sequence_id, f"{base}/cameras", config.camera_width)
        rec.flush()
        rec.disconnect()
    return Path(out)
