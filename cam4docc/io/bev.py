"""PowerBEV's own BEV task: its forecasts (written beside the 3D ones) and its ground truth, drawn
from a built root's boxes as PowerBEV / FIERY draw theirs (``powerbev/data.py``: ``get_label``,
``_get_poly_region_in_image``, ``refine_instance_poly``).

Forecast files (``cam4docc predict`` of a PowerBEV checkpoint; docs/format.md)::

    PRED/bev/<sequence_id>.npz   segmentation uint8 (Nf+1) x X x Y (0 background, 1 GMO),
                                 instance int32 (Nf+1) x X x Y (0 none), x_bound / y_bound
                                 float64 (lower, upper, step) metres, writer (PRED/writer.json's id)

frames t = 0..Nf, in the present ego frame, rows along x (forward), columns along y (left).

Ground truth (``bev_labels``), per frame t = -Np..Nf, in PowerBEV's frame: the present key frame's
ego pose at its LIDAR_TOP timestamp with yaw only (PowerBEV's "flat egopose"). Each instance's box
(``InstanceMeta.boxes``, stored in the present LiDAR frame; moved through the present frame's
``global_from_lidar`` and ``ego_from_lidar``) has its four bottom corners (nuScenes ``Box.
bottom_corners``) rounded to cells ``round((p - lower) / step)``; a box with any corner outside
the bounds is not drawn in that frame; the others are filled with ``cv2.fillPoly`` (OpenCV comes
with nuscenes-devkit) in id order, with the instance id. A box first drawn at t >= 1 (never inside
the bounds at t <= 0) is not drawn at all (PowerBEV's ``visible_instance_set``).
Options: ``categories`` "powerbev" (nuScenes: category names containing ``vehicle``; Lyft: bus,
car, construction_vehicle, trailer, truck, as PowerBEV filters) or "gmo" (every valid instance);
``poses`` "built" (the boxes as built: the paper's constant-velocity gap filling) or "powerbev"
(PowerBEV's ``refine_instance_poly``: from the instance's first frame to the last frame of the
sequence every frame without an annotated box (gaps the builder filled included) holds the
previous box, and a box whose centre moved at most 1 m
in both global x and y since the previous (held) box is replaced by it).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cam4docc import geometry
from cam4docc.errors import damaged_file_errors
from cam4docc.io.atomic import atomic_path, write_npz_deterministic
from cam4docc.io.labels import LabelFormatError, SequenceMeta
from cam4docc.io.npz import read_npz
from cam4docc.io.paths import safe_name

BEV_DIR = "bev"
CATEGORY_RULES = {
    "powerbev": "PowerBEV's: nuScenes categories containing 'vehicle'; Lyft bus, car, construction_vehicle, trailer, "
                "truck",
    "gmo": "every valid instance of the built root (the eight GMO classes)",
}
POSE_RULES = {
    "built": "the boxes as built (gaps filled at constant velocity, as the paper says)",
    "powerbev": "PowerBEV's refine_instance_poly: missing frames hold the previous box to the sequence's end, and a "
                "box that moved <= 1 m in global x and y keeps the previous one",
}
#: PowerBEV's Lyft categories (``record_instance``)
LYFT_VEHICLES = ("bus", "car", "construction_vehicle", "trailer", "truck")
#: nuScenes ``Box.bottom_corners`` in box units (x along the length, y along the width), in its order
BOTTOM_CORNERS = np.array([[1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0]])
HOLD_DISTANCE = 1.0  # metres (PowerBEV's ``_check_consistency`` threshold)


def bev_shape(x_bound, y_bound) -> tuple[int, int]:
    """X x Y cells of the bounds (lower, upper, step) metres (extent / step, rounded)."""
    return tuple(int(round((b[1] - b[0]) / b[2])) for b in (x_bound, y_bound))


# --------------------------------------------------------------------------- forecasts
def bev_forecast_path(pred_dir: str | os.PathLike, sequence_id: str) -> Path:
    return Path(pred_dir) / BEV_DIR / f"{safe_name(sequence_id, 'sequence id')}.npz"


def write_bev_forecast(pred_dir: str | os.PathLike, sequence_id: str, segmentation: np.ndarray, instance: np.ndarray,
                       x_bound, y_bound, writer: str | None = None) -> Path:
    """Store one sequence's BEV forecast (module docstring): ``segmentation`` uint8 and
    ``instance`` int ``(Nf+1) x X x Y``; ``writer``: the folder's writer id."""
    segmentation, instance = np.asarray(segmentation), np.asarray(instance)
    shape = bev_shape(x_bound, y_bound)
    if segmentation.ndim != 3 or segmentation.shape[1:] != shape or instance.shape != segmentation.shape:
        raise ValueError(f"{sequence_id}: BEV segmentation {segmentation.shape} and instance {instance.shape} must "
                         f"both be (Nf+1) x {shape[0]} x {shape[1]} for the bounds {x_bound}, {y_bound}")
    path = bev_forecast_path(pred_dir, sequence_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"segmentation": segmentation.astype(np.uint8), "instance": instance.astype(np.int32),
              "x_bound": np.asarray(x_bound, np.float64), "y_bound": np.asarray(y_bound, np.float64)}
    if writer is not None:
        arrays["writer"] = np.asarray(writer)
    with atomic_path(path) as tmp:
        write_npz_deterministic(tmp, arrays)
    return path


def read_bev_forecast(pred_dir: str | os.PathLike, sequence_id: str) -> dict[str, np.ndarray]:
    """``write_bev_forecast``'s arrays; LabelFormatError naming the file when missing or malformed."""
    path = bev_forecast_path(pred_dir, sequence_id)
    if not path.is_file():
        raise LabelFormatError(f"{path}: no BEV forecast (cam4docc predict writes one for PowerBEV checkpoints)")
    limit = 64 << 20  # bytes per member: 200 x 200 cells x 8 frames x 4 bytes is 1.3 MB
    try:
        arrays = read_npz(path, limit=lambda name, arrays: (limit, "a BEV forecast member"))
    except damaged_file_errors() as error:
        raise LabelFormatError(f"{path}: cannot read BEV forecast: {type(error).__name__}: {error}") from error
    missing = [k for k in ("segmentation", "instance", "x_bound", "y_bound") if k not in arrays]
    if missing:
        raise LabelFormatError(f"{path}: malformed BEV forecast: no {', '.join(missing)}")
    shape = bev_shape(arrays["x_bound"], arrays["y_bound"])
    if arrays["segmentation"].ndim != 3 or arrays["segmentation"].shape[1:] != shape or (
            arrays["instance"].shape != arrays["segmentation"].shape):
        raise LabelFormatError(f"{path}: malformed BEV forecast: segmentation {arrays['segmentation'].shape}, "
                               f"instance {arrays['instance'].shape}, bounds of {shape[0]} x {shape[1]} cells")
    return arrays


# --------------------------------------------------------------------------- ground truth
def flat_ego_from_lidar(meta: SequenceMeta, fallback_ego_from_lidar: np.ndarray) -> np.ndarray:
    """4 x 4: PowerBEV's BEV frame (the present ego pose, yaw only) <- the present LiDAR frame;
    the present frame's ``ego_from_lidar``, or ``fallback_ego_from_lidar`` for a root built without it."""
    present = next(frame for frame in meta.frames if frame.t == 0)
    ego_from_lidar = np.asarray(present.ego_from_lidar if present.ego_from_lidar is not None
                                else fallback_ego_from_lidar, np.float64)
    global_from_lidar = np.asarray(present.global_from_lidar, np.float64)
    global_from_ego = global_from_lidar @ geometry.invert_transform(ego_from_lidar)
    flat = geometry.make_transform(geometry.yaw_to_matrix(geometry.matrix_to_yaw(global_from_ego[:3, :3])),
                                   global_from_ego[:3, 3])
    return geometry.invert_transform(flat) @ global_from_lidar


def _keeps(category: str, source: str, categories: str) -> bool:
    if categories == "gmo":
        return True
    return category in LYFT_VEHICLES if source == "lyft" else "vehicle" in category


def _held_boxes(boxes: dict[int, tuple], last_t: int, global_from_present: np.ndarray) -> dict[int, tuple]:
    """PowerBEV's ``refine_instance_poly`` on one instance's boxes {t: (centre, rotation, size)}."""
    first = min(boxes)
    held = {first: boxes[first]}
    for t in range(first + 1, last_t + 1):
        previous = held[t - 1]
        if t not in boxes:
            held[t] = previous
            continue
        moved = geometry.transform_points(global_from_present, np.stack([boxes[t][0], previous[0]]))
        near = np.all(np.abs(moved[0, :2] - moved[1, :2]) <= HOLD_DISTANCE)
        held[t] = previous if near else boxes[t]
    return held


def box_cells(centre: np.ndarray, rotation: np.ndarray, size, x_bound, y_bound) -> np.ndarray | None:
    """A box in the BEV frame (centre m, rotation 3 x 3, size (w, l, h) m) -> its bottom corners as
    ``4 x 2`` int32 (column, row) cell vertices for ``cv2.fillPoly``, or None when a corner is
    outside the bounds (PowerBEV's ``_get_poly_region_in_image``)."""
    w, length, h = size
    local = np.column_stack([BOTTOM_CORNERS[:, 0] * length / 2, BOTTOM_CORNERS[:, 1] * w / 2, np.full(4, -h / 2)])
    corners = (local @ np.asarray(rotation).T + centre)[:, :2]
    low, high = corners.min(0), corners.max(0)
    if not (x_bound[0] <= low[0] and high[0] <= x_bound[1] and y_bound[0] <= low[1] and high[1] <= y_bound[1]):
        return None
    lower, step = np.array([x_bound[0], y_bound[0]]), np.array([x_bound[2], y_bound[2]])
    cells = np.round((corners - lower) / step).astype(np.int32)
    return np.ascontiguousarray(cells[:, ::-1])


def bev_labels(meta: SequenceMeta, x_bound, y_bound, source: str, fallback_ego_from_lidar: np.ndarray,
               categories: str = "powerbev", poses: str = "built") -> np.ndarray:
    """BEV instance ids int32 ``(Np+Nf+1) x X x Y`` (t = -Np..Nf; 0 background, else the built
    instance id) of one sequence, drawn as PowerBEV draws its labels (module docstring);
    ``source``: the root's ("nuscenes" | "lyft"); ``fallback_ego_from_lidar`` 4 x 4 for roots built
    without ``FrameMeta.ego_from_lidar``. Segmentation is ``ids > 0``."""
    import cv2  # installed with nuscenes-devkit (opencv-python)

    if categories not in CATEGORY_RULES or poses not in POSE_RULES:
        raise ValueError(f"BEV labels: categories must be one of {tuple(CATEGORY_RULES)} and poses one of "
                         f"{tuple(POSE_RULES)}, got {categories!r}, {poses!r}")
    times = sorted(frame.t for frame in meta.frames)
    flat_from_present = flat_ego_from_lidar(meta, fallback_ego_from_lidar)
    global_from_present = np.asarray(next(f for f in meta.frames if f.t == 0).global_from_lidar, np.float64)
    shape = bev_shape(x_bound, y_bound)
    ids = np.zeros((len(times), *shape), np.int32)
    drawn_by_present: set[int] = set()
    polygons: dict[int, list[tuple[int, np.ndarray]]] = {t: [] for t in times}
    for instance in sorted(meta.instances, key=lambda i: i.id):
        if not _keeps(instance.category, source, categories) or not instance.boxes:
            continue
        boxes = {int(b["t"]): (np.asarray(b["centre"], np.float64), geometry.quaternion_to_matrix(b["rotation"]),
                               b["size"]) for b in instance.boxes if poses == "built" or not b.get("interpolated")}
        if poses == "powerbev" and boxes:
            boxes = _held_boxes(boxes, times[-1], global_from_present)
        for t, (centre, rotation, size) in boxes.items():
            centre = geometry.transform_points(flat_from_present, centre[None])[0]
            cells = box_cells(centre, flat_from_present[:3, :3] @ rotation, size, x_bound, y_bound)
            if cells is not None and t in polygons:
                polygons[t].append((instance.id, cells))
                if t <= 0:
                    drawn_by_present.add(instance.id)
    for k, t in enumerate(times):
        for ident, cells in polygons[t]:
            if t > 0 and ident not in drawn_by_present:
                continue
            cv2.fillPoly(ids[k], [cells], int(ident))
    return ids
