"""One sequence, from records to everything ``cam4docc.io.write_sequence`` stores.

``SceneContext`` holds the per-scene work that the windows of a scene share (GMO tracks with
gaps filled, nuScenes-Occupancy files already read); ``build_sequence`` turns one window into
labels and metadata. Fine labels stay in each key frame's own grid (``cam4docc.io.fine``): a
window stores only which frames it uses, their transforms and its instances' voxels.
"""

from __future__ import annotations

import dataclasses
import os
from collections import Counter
from pathlib import Path

import numpy as np

from cam4docc import geometry
from cam4docc.builder.config import BuildConfig
from cam4docc.builder.reference_mode import (
    REFERENCE_CLASSES,
    REFERENCE_V12_CLASSES,
    reference_category,
    reference_labels,
)
from cam4docc.builder.sequences import Window, sequence_id
from cam4docc.builder.tracks import scene_tracks, window_instances
from cam4docc.builder.voxelise import OccupancyError, assign_fine_instances, gmo_labels, load_occupancy
from cam4docc.io.fine import MOVABLE, FineFrame, FineLinks
from cam4docc.io.labels import IGNORE, CameraMeta, FrameMeta, InstanceMeta, SequenceMeta
from cam4docc.io.paths import safe_child
from cam4docc.io.sparse import SparseFrames
from cam4docc.sources.records import LIDAR_POINT_BYTES, KeyFrameRecord, SceneRecord
from cam4docc.tasks import GMO_CATEGORIES, category_id

OCC_CLASS_NAMES = {
    1: "barrier", 2: "bicycle", 3: "bus", 4: "car", 5: "construction_vehicle", 6: "motorcycle",
    7: "pedestrian", 8: "traffic_cone", 9: "trailer", 10: "truck", 11: "driveable_surface",
    12: "other_flat", 13: "sidewalk", 14: "terrain", 15: "manmade", 16: "vegetation", IGNORE: "ignore",
}


class InputError(ValueError):
    """An input file a sequence needs is missing or broken; the message names it."""


@dataclasses.dataclass
class BuiltSequence:
    """Everything stored for one sequence, plus counts for the build summary."""

    meta: SequenceMeta
    gmo: SparseFrames
    centres: np.ndarray  # float32 (Np + Nf + 1) x (K + 1) x 3, metres
    fine: FineLinks | None
    stats: Counter
    #: the key frames ``fine`` links to, by name (written once per root by the runner)
    frames: dict[str, FineFrame] = dataclasses.field(default_factory=dict)


class SceneContext:
    """Per-scene state shared by its windows. ``dataroot``: where the records' relative paths
    start; ``with_fine``: read nuScenes-Occupancy (each frame's ``occupancy_path``)."""

    def __init__(self, scene: SceneRecord, config: BuildConfig, dataroot: str | os.PathLike, with_fine: bool):
        if [frame.index for frame in scene.frames] != list(range(len(scene.frames))):
            raise ValueError(f"scene {scene.name}: key frames must be in order with index 0..{len(scene.frames) - 1}")
        self.scene = scene
        self.config = config
        self.dataroot = Path(dataroot)
        self.with_fine = with_fine
        self.grid = geometry.VoxelGrid.from_config(config.grid)
        self.occupancy_grid = geometry.VoxelGrid.from_config(config.occupancy_grid)
        self.tracks = scene_tracks(scene, config.include_emergency)
        self._track_number = {id(track): n + 1 for n, track in enumerate(self.tracks)}
        self._occupancy: dict[int, tuple[FineFrame, np.ndarray, np.ndarray]] = {}

    def check_inputs(self, window: Window) -> None:
        """InputError naming the first camera, LiDAR or occupancy file of the window that is missing
        (or a LiDAR file whose size is not a whole number of points: the data loader reads it)."""
        for frame in (self.scene.frames[k] for k in window.frame_indices):
            where = f"scene {self.scene.name}, sample {frame.sample_token}"
            for path in [camera.path for camera in frame.cameras] + [frame.lidar_path]:
                if not safe_child(self.dataroot, path, f"{where}: file name").is_file():
                    raise InputError(f"{where}: missing file {self.dataroot / path}")
            lidar_bytes = (self.dataroot / frame.lidar_path).stat().st_size
            if lidar_bytes % LIDAR_POINT_BYTES:
                raise InputError(f"{where}: LiDAR file {self.dataroot / frame.lidar_path}: {lidar_bytes} bytes is "
                                 f"not a whole number of {LIDAR_POINT_BYTES}-byte points (x y z intensity ring, "
                                 "float32): a damaged download?")
            if self.with_fine and frame.index >= window.present:
                if frame.occupancy_path is None or not Path(frame.occupancy_path).is_file():
                    raise InputError(f"scene {self.scene.name}, sample {frame.sample_token}: "
                                     f"missing occupancy file {frame.occupancy_path}")

    def occupancy(self, frame: KeyFrameRecord, window: Window) -> tuple[FineFrame, np.ndarray]:
        """The frame's fine voxels in its own LiDAR grid (``occupancy_grid``) and the track of each
        of its movable-class voxels (``assign_fine_instances`` over every GMO track's box at that
        key frame): uint16 1 + index into ``tracks``, 0 = none. Computed once per scene; frames
        before the window are forgotten (windows come in order)."""
        for key in [k for k in self._occupancy if k < window.present]:
            del self._occupancy[key]
        if frame.index not in self._occupancy:
            try:
                flat, cls = load_occupancy(frame.occupancy_path, self.occupancy_grid)
            except OccupancyError as error:
                raise InputError(f"scene {self.scene.name}, sample {frame.sample_token}: {error}") from error
            lidar_from_global = geometry.invert_transform(frame.global_from_lidar)
            boxes = [(n + 1, geometry.transform_points(lidar_from_global, box.centre[None])[0], box.size,
                      lidar_from_global[:3, :3] @ box.rotation)
                     for n, box in ((n, track.boxes.get(frame.index)) for n, track in enumerate(self.tracks)) if box]
            track = assign_fine_instances(self.occupancy_grid, flat, cls, boxes, self.config.fine_instance_margin)
            self._occupancy[frame.index] = FineFrame(self.occupancy_grid, flat, cls), track[MOVABLE[cls]]
        return self._occupancy[frame.index]

    def track_number(self, track) -> int:
        """1 + the index of ``track`` in ``tracks``."""
        return self._track_number[id(track)]


def build_sequence(context: SceneContext, window: Window) -> BuiltSequence:
    """Labels and metadata of one window of ``context.scene`` (see ``cam4docc.io.labels``)."""
    config, grid, scene = context.config, context.grid, context.scene
    frames = [scene.frames[k] for k in window.frame_indices]
    present = frames[window.num_past]
    lidar_from_global = geometry.invert_transform(present.global_from_lidar)
    eight = config.gmo_classes == "eight"
    if config.preset == "reference":
        classes = tuple(REFERENCE_V12_CLASSES) if eight else REFERENCE_CLASSES
        instances, gmo, centres = reference_labels(scene, context.tracks, window, lidar_from_global, grid, classes)
        dropped = Counter()
    else:
        instances, dropped = window_instances(context.tracks, window, lidar_from_global, config)
        gmo, centres = gmo_labels(
            grid, instances, window.num_past, window.num_future, config.box_mode, config.flow_centre
        )
    # each instance's GMO category: its track's, or in the reference's V1.2 the one its rules give
    category = {i.id: reference_category(i.track.category) if config.preset == "reference" and eight
                else i.track.gmo_class for i in instances}
    stats = Counter({"sequences": 1, "instances": len(instances), "voxels/gmo_inflated": len(gmo.index)})
    stats.update({f"dropped_instances/{reason}": n for reason, n in dropped.items()})
    stats.update(f"instances/{name}" for name in category.values())
    if eight:
        gmo = _with_categories(gmo, category, stats)

    fine, used = None, {}
    if context.with_fine:
        fine, used = _fine_links(context, window, frames[window.num_past:], lidar_from_global, instances, stats)

    meta = SequenceMeta(
        sequence_id=window.sequence_id,
        split=scene.split,
        scene_token=scene.token,
        scene_name=scene.name,
        frames=[_frame_meta(frame, t - window.num_past, lidar_from_global) for t, frame in enumerate(frames)],
        instances=[
            InstanceMeta(i.id, i.track.instance_token, i.track.category, category[i.id], i.first_t, i.last_t, boxes)
            for i, boxes in zip(instances, _boxes_meta(instances, window))
        ],
    )
    return BuiltSequence(meta, gmo, centres, fine, stats, used)


def _with_categories(gmo: SparseFrames, category: dict[int, str], stats: Counter) -> SparseFrames:
    """``gmo`` with the payload ``category`` (uint8 M, 1..8: ``cam4docc.tasks.category_id``) of each
    voxel's instance; ``category``: instance id -> GMO category name. Counts each category's
    voxels in ``stats`` (``voxels/gmo_<category>``)."""
    of_instance = np.zeros(max(category, default=0) + 1, np.uint8)
    for ident, name in category.items():
        of_instance[ident] = category_id(name)
    voxel_category = of_instance[gmo.values["instance"]]
    counts = np.bincount(voxel_category, minlength=len(GMO_CATEGORIES) + 1)
    stats.update({f"voxels/gmo_{GMO_CATEGORIES[c - 1]}": int(counts[c]) for c in np.flatnonzero(counts[1:]) + 1})
    return SparseFrames(gmo.shape, gmo.offsets, gmo.index, {**gmo.values, "category": voxel_category})


def _fine_links(context: SceneContext, window: Window, frames: list[KeyFrameRecord], lidar_from_global: np.ndarray,
                instances: list, stats: Counter) -> tuple[FineLinks, dict[str, FineFrame]]:
    """The window's fine labels as links to its output frames t = 0..Nf: a movable voxel takes the
    window's id of its track when that track is a valid instance labelled at t, else none (ignored)."""
    names, transforms, ids_per_frame, used = [], [], [], {}
    for t, frame in enumerate(frames):
        fine, track = context.occupancy(frame, window)
        window_id = np.zeros(len(context.tracks) + 1, np.uint16)
        for instance in instances:
            if t in instance.labelled:
                window_id[context.track_number(instance.track)] = instance.id
        ids = window_id[track]
        ids_per_frame.append(ids)
        names.append(sequence_id(context.scene.name, frame.index))
        transforms.append(lidar_from_global @ frame.global_from_lidar)
        used[names[-1]] = fine
        counts = np.bincount(fine.cls, minlength=256)
        stats.update({f"voxels/fine_{OCC_CLASS_NAMES[int(v)]}": int(counts[v]) for v in np.flatnonzero(counts)})
        stats["voxels/fine_gmo_assigned"] += int(np.count_nonzero(ids))
    links = FineLinks(names, np.stack(transforms), ids_per_frame)
    return links, used


def _boxes_meta(instances: list, window: Window) -> list[list[dict]]:
    """Each instance's present-frame boxes as InstanceMeta stores them, one quaternion
    conversion for all (0.1 mm / 1e-6 precision keeps the JSON small); a box filled into a gap of
    its track (no annotation at that key frame) says ``"interpolated": true``."""
    keys = [(n, t) for n, instance in enumerate(instances) for t in sorted(instance.boxes)]
    if not keys:
        return [[] for _ in instances]
    boxes = [instances[n].boxes[t] for n, t in keys]
    centres = np.round(np.stack([b.centre for b in boxes]), 4).tolist()
    sizes = np.round(np.stack([b.size for b in boxes]), 4).tolist()
    rotations = np.round(geometry.matrices_to_quaternions(np.stack([b.rotation for b in boxes])), 6).tolist()
    result: list[list[dict]] = [[] for _ in instances]
    for (n, t), centre, size, rotation in zip(keys, centres, sizes, rotations):
        box = {"t": t, "centre": centre, "size": size, "rotation": rotation}
        track_box = instances[n].track.boxes.get(window.frame_indices[window.num_past + t])
        if track_box is not None and track_box.interpolated:
            box["interpolated"] = True
        result[n].append(box)
    return result


def _rounded(matrix) -> list:
    """A pose or intrinsic matrix for the JSON: 1e-6 (a micrometre, a microradian, a millionth of
    a pixel) is far below any sensor's precision and halves the metadata."""
    return np.round(np.asarray(matrix, dtype=np.float64), 6).tolist()


def _frame_meta(frame: KeyFrameRecord, t: int, present_from_global: np.ndarray) -> FrameMeta:
    global_from_lidar = frame.global_from_lidar
    lidar_from_global = geometry.invert_transform(global_from_lidar)
    cameras = [
        CameraMeta(
            channel=camera.channel,
            path=camera.path,
            width=int(camera.width),
            height=int(camera.height),
            intrinsic=_rounded(camera.intrinsic),
            # Through the camera's own ego pose: the car moves between the LiDAR sweep and the exposure.
            lidar_from_camera=_rounded(
                geometry.compose(lidar_from_global, camera.global_from_ego, camera.ego_from_camera)
            ),
        )
        for camera in frame.cameras
    ]
    return FrameMeta(
        t=t,
        sample_token=frame.sample_token,
        timestamp=int(frame.timestamp),
        lidar_token=frame.lidar_token,
        lidar_path=frame.lidar_path,
        global_from_lidar=_rounded(global_from_lidar),
        present_from_lidar=_rounded(present_from_global @ global_from_lidar),
        cameras=cameras,
        ego_from_lidar=_rounded(frame.ego_from_lidar),
    )
