"""Task-1 labels as the reference implementation makes them (``build.preset=reference``).

The public Cam4DOcc code (github haomo-ai/Cam4DOcc, ``Cam4DOccDataset.record_instance`` /
``refine_instance_poly`` and ``LoadInstanceWithFlow``) differs from the paper's rules in ways
that change the labels; this module follows it rule for rule, so the paper-faithful builder
(``tracks.window_instances``, ``voxelise.gmo_labels``) stays free of them. ``docs/format.md``
lists each rule beside the paper's. In short, per window of key frames t = -Np..Nf:

1. ``reference_tracks``: annotations whose category contains ``vehicle`` or ``human``; one of
   visibility 1 is skipped until its instance has been taken once, one at t > 0 of an instance
   not taken at t <= 0 is skipped. Ids 1..K in order of first appearance (frame, then the
   sample's annotation order); the size is that of the first annotation.
2. ``refine_poses``: each track runs from its first frame to t = Nf; a missing frame, or a move
   of at most ``FREEZE_METRES`` along both x and y (global frame) since the previous kept pose,
   holds the previous pose.
3. ``box_voxels``: a box whose 8 corners are not all inside the grid is not drawn in that frame;
   an instance drawn at no t <= 0 is not drawn at t > 0. A drawn box fills every voxel whose
   index lies in ``round((corner - lower) / voxel)`` min..max of its corners, inclusive; a
   later instance overwrites an earlier one.
4. ``block_centres``: the instance of each 4 x 4 x 4 block is the mode of its voxels (empty
   voxels count as distinct values, ties to the smaller id); an instance's centre is the
   block-index mean of its blocks, rounded (half to even), at that block's centre in metres.
   Stored as ``centres``, it gives the reference's backward flow target exactly (its flow is
   target - block centre, in 0.8 m units; ours is target - voxel centre, in metres).

With ``build.gmo_classes=eight`` it follows the reference's V1.2 (``use_separate_classes=True``):
step 1 keeps the annotations whose category name contains one of ``REFERENCE_V12_CLASSES``
instead, and each instance's voxels carry its category, ``reference_category``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cam4docc import geometry
from cam4docc.builder.sequences import Window
from cam4docc.builder.tracks import PresentBox, Track, WindowInstance
from cam4docc.io.sparse import SparseFrames
from cam4docc.sources.records import SceneRecord

#: Category-name parts that make an annotation GMO (the reference's ``classes`` of its V1.1).
REFERENCE_CLASSES = ("vehicle", "human")
#: Its V1.2 (``OCFNet_in_Cam4DOcc_V1.2.py``: ``class_names``, ``use_separate_classes=True``): the
#: category-name parts that make an annotation GMO, in the order its ``record_instance`` tests
#: them, each with the category it gives (the first part contained wins: so
#: ``human.pedestrian.construction_worker`` is a construction vehicle, and ``vehicle.emergency.*``
#: is not GMO).
REFERENCE_V12_CLASSES = {
    "vehicle.bicycle": "bicycle", "bus": "bus", "car": "car", "construction": "construction_vehicle",
    "motorcycle": "motorcycle", "trailer": "trailer", "truck": "truck", "pedestrian": "pedestrian",
}
#: A move of at most this many metres along x and along y holds the previous pose.
FREEZE_METRES = 1.0
#: Voxels per block edge of the reference's flow grid (0.8 m blocks at 0.2 m voxels).
FLOW_BLOCK = 4


@dataclasses.dataclass
class ReferenceTrack:
    """One instance of a window as the reference records it: ``id`` 1..K, the scene ``track``
    (category, token), ``size`` (w, l, h) m of its first annotation, and ``poses[t]`` =
    (centre (3,) m, rotation 3 x 3 box -> global) of its annotations taken at t."""

    id: int
    track: Track
    size: np.ndarray
    poses: dict[int, tuple[np.ndarray, np.ndarray]]


def reference_category(category: str) -> str | None:
    """The GMO category the reference's V1.2 gives a dataset category name (``REFERENCE_V12_CLASSES``),
    None when it is not GMO there."""
    return next((name for part, name in REFERENCE_V12_CLASSES.items() if part in category), None)


def reference_tracks(scene: SceneRecord, tracks: list[Track], window: Window,
                     classes: tuple[str, ...] = REFERENCE_CLASSES) -> list[ReferenceTrack]:
    """The window's instances by the reference's selection rules (step 1 of the module
    docstring), in id order, poses not yet refined. ``tracks``: the scene's GMO tracks
    (``tracks.scene_tracks``); an annotation of an instance not among them is not GMO.
    ``classes``: the category-name parts that make an annotation GMO (V1.1's, or V1.2's)."""
    by_token = {track.instance_token: track for track in tracks}
    taken: dict[str, ReferenceTrack] = {}
    for k in window.frame_indices:
        t = k - window.present
        for box in scene.frames[k].boxes:
            if box.instance_token not in by_token or not any(name in box.category for name in classes):
                continue
            seen = box.instance_token in taken
            if not seen and (box.visibility == 1 or t > 0):
                continue
            pose = (np.asarray(box.translation, np.float64), geometry.quaternion_to_matrix(box.rotation))
            if not seen:
                taken[box.instance_token] = ReferenceTrack(len(taken) + 1, by_token[box.instance_token],
                                                           np.asarray(box.size, np.float64), {})
            taken[box.instance_token].poses[t] = pose
    return list(taken.values())


def refine_poses(poses: dict[int, tuple], last_t: int) -> dict[int, tuple]:
    """Step 2: poses from the first t to ``last_t``, gaps and small moves holding the previous pose."""
    first = min(poses)
    refined = {first: poses[first]}
    for t in range(first + 1, last_t + 1):
        previous, pose = refined[t - 1], poses.get(t)
        small = pose is not None and np.all(np.abs(pose[0][:2] - previous[0][:2]) <= FREEZE_METRES)
        refined[t] = previous if pose is None or small else pose
    return refined


def box_index_range(grid: geometry.VoxelGrid, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Step 3 for one box: its corners ``8 x 3`` (metres, grid frame) -> the inclusive index range
    (lo (3,), hi (3,), int64, clipped to the grid), or None when a corner is outside the grid."""
    lower, upper = np.asarray(grid.lower, np.float64), np.asarray(grid.upper, np.float64)
    low, high = corners.min(axis=0), corners.max(axis=0)
    if np.any(low < lower) or np.any(high > upper):
        return None
    # the reference's arithmetic, operation for operation: its start is the first voxel centre
    resolution = (upper - lower) / np.asarray(grid.shape)
    start = lower + resolution / 2.0
    index = np.round((np.stack([low, high]) - start + resolution / 2.0) / resolution).astype(np.int64)
    return index[0], np.minimum(index[1], np.asarray(grid.shape) - 1)


def fill_boxes(grid: geometry.VoxelGrid, ranges: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
    """Step 3's fill: ``ranges`` [(id, lo (3,), hi (3,))] in drawing order -> sorted flat indices M
    (int64) and their ids M (uint16), a later range overwriting an earlier one."""
    flats, ids = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for ident, lo, hi in ranges:
        axes = np.meshgrid(*(np.arange(a, b + 1) for a, b in zip(lo, hi)), indexing="ij")
        flats.append(grid.flatten(np.stack([a.reshape(-1) for a in axes], axis=-1)))
        ids.append(np.full(flats[-1].shape, ident, np.int64))
    flat, ident = np.concatenate(flats)[::-1], np.concatenate(ids)[::-1]
    flat, last = np.unique(flat, return_index=True)  # first in the reversed order = drawn last
    return flat, ident[last].astype(np.uint16)


def block_instances(grid: geometry.VoxelGrid, flat: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 4's mode: voxels (sorted flat M, ids M) -> the ``FLOW_BLOCK``-coarsened grid's
    occupied blocks (flat B, int64) and their instance ids B (int64, 0 = none): the most frequent
    id, ties to the smaller; an id seen once loses to the empty voxels of a block (each of
    them a distinct value of the same count, and smaller than any id)."""
    coarse = grid.coarsen(FLOW_BLOCK)
    block = coarse.flatten(grid.unflatten(flat) // FLOW_BLOCK)
    stride = int(ids.max(initial=0)) + 1
    key, counts = np.unique(block * stride + ids, return_counts=True)
    pair_block, pair_id = np.divmod(key, stride)
    # per block: the largest count first, then the smaller id
    order = np.lexsort((pair_id, -counts, pair_block))
    pair_block, pair_id, counts = pair_block[order], pair_id[order], counts[order]
    first = np.concatenate([[True], pair_block[1:] != pair_block[:-1]]) if len(key) else np.zeros(0, bool)
    blocks, start = pair_block[first], np.flatnonzero(first)
    filled = np.add.reduceat(counts, start) if len(start) else np.zeros(0, np.int64)
    winner = np.where((counts[first] == 1) & (filled < FLOW_BLOCK ** 3), 0, pair_id[first])
    return blocks, winner


def block_centres(grid: geometry.VoxelGrid, flat: np.ndarray, ids: np.ndarray, num_ids: int) -> np.ndarray:
    """Step 4's centres of one frame: ``(num_ids + 1) x 3`` metres (row 0 unused), NaN for an id
    without voxels. An id with voxels but no block of its own gets the mean of its voxel
    centres (the reference gives its voxels no flow there; ours must be finite)."""
    coarse = grid.coarsen(FLOW_BLOCK)
    centres = np.full((num_ids + 1, 3), np.nan)
    counts = np.bincount(ids, minlength=num_ids + 1)
    if counts.any():
        sums = np.zeros((num_ids + 1, 3))
        np.add.at(sums, ids, grid.flat_to_centre(flat))
        centres[counts > 0] = sums[counts > 0] / counts[counts > 0, None]
    blocks, owner = block_instances(grid, flat, ids)
    keep = owner > 0
    block_counts = np.bincount(owner[keep], minlength=num_ids + 1)
    sums = np.zeros((num_ids + 1, 3))
    np.add.at(sums, owner[keep], coarse.unflatten(blocks[keep]).astype(np.float64))
    has = block_counts > 0
    centres[has] = coarse.index_to_centre(np.round(sums[has] / block_counts[has, None]))
    return centres


def reference_labels(
    scene: SceneRecord, tracks: list[Track], window: Window, present_from_global: np.ndarray, grid: geometry.VoxelGrid,
    classes: tuple[str, ...] = REFERENCE_CLASSES,
) -> tuple[list[WindowInstance], SparseFrames, np.ndarray]:
    """The reference's task-1 labels of one window, in the present frame; ``classes``: as
    ``reference_tracks`` (``tuple(REFERENCE_V12_CLASSES)`` for its V1.2).

    Returns the instances (ids 1..K; ``boxes``: the refined poses, ``labelled``: the output
    frames that draw them), ``SparseFrames`` of t = 0..Nf (payload ``instance`` uint16) and
    ``centres`` float32 (Np + Nf + 1) x (K + 1) x 3 metres (``block_centres``; row 0 unused)."""
    instances = reference_tracks(scene, tracks, window, classes)
    present_rotation = present_from_global[:3, :3]
    boxes = {}
    for instance in instances:
        for t, (centre, box_rotation) in refine_poses(instance.poses, window.num_future).items():
            boxes.setdefault(instance.id, {})[t] = PresentBox(
                geometry.transform_points(present_from_global, centre[None])[0], present_rotation @ box_rotation,
                instance.size)
    centres = np.full((window.num_past + window.num_future + 1, len(instances) + 1, 3), np.nan, np.float32)
    drawn_at_past, frames, labelled = set(), [], {}
    for t in range(-window.num_past, window.num_future + 1):
        ranges = []
        for instance in instances:
            box = boxes[instance.id].get(t)
            if box is None or (t > 0 and instance.id not in drawn_at_past):
                continue
            span = box_index_range(grid, geometry.box_corners(box.centre, box.size, box.rotation))
            if span is None:
                continue
            if t <= 0:
                drawn_at_past.add(instance.id)
            ranges.append((instance.id, *span))
        flat, ids = fill_boxes(grid, ranges)
        centres[t + window.num_past] = block_centres(grid, flat, ids, len(instances))
        if t >= 0:
            frames.append((flat, {"instance": ids}))
            for ident in np.unique(ids):
                labelled.setdefault(int(ident), []).append(t)
    result = [WindowInstance(i.id, i.track, boxes[i.id], tuple(labelled.get(i.id, ()))) for i in instances]
    return result, SparseFrames.concatenate(grid.shape, frames), centres
