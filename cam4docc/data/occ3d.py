"""Inputs of an occupancy-input forecaster on the Occ3D protocol, from a built Occ3D root.

For future step k of a window, everything is expressed in future frame k's own ego frame (where
the protocol scores it), with the ego poses of the root (known future poses, as the
``static-ego`` and ``constant-velocity`` references use them):

- ``frames``: ``(Np + 1) x X x Y x Z`` uint8: the Np input frames' ground-truth labels moved into
  frame k (``UNKNOWN`` = 18 where a voxel of frame k lies outside that input frame's grid), then
  the present frame's labels as they are (not moved: what copying the present shows);
- ``base``: ``X x Y x Z`` uint8, the present moved into frame k, its unknown voxels taken from the
  unmoved present (the forecast the network starts from). With ``base="extrapolated"`` each
  movable object of the present is first moved on at the velocity it showed since the frame
  before (``object_motions``, ``extrapolate``: occupancy alone, no boxes);
- ``target``: frame k's labels (``X x Y x Z`` uint8), when the root has them.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from cam4docc import occ3d
from cam4docc.io.occ3d import move_to_frame

#: The id of a voxel that no input frame covers (after the 18 labels).
UNKNOWN = occ3d.NUM_LABELS
NUM_INPUT_IDS = occ3d.NUM_LABELS + 1
#: The bases ``window_inputs`` forms (module docstring).
BASES = ("static", "extrapolated")
#: The farthest (metres) an object may move between two key frames and be matched: 0.5 s at 72 km/h.
MAX_STEP_METRES = 10.0


def _centres(components: np.ndarray, count: int) -> np.ndarray:
    """``count x 2``: the mean x, y voxel index of each component 1..count of ``components``."""
    index = np.nonzero(components)
    ids = components[index]
    voxels = np.bincount(ids, minlength=count + 1)[1:]
    return np.stack([np.bincount(ids, index[axis], count + 1)[1:] / voxels for axis in (0, 1)], axis=1)


def object_motions(previous: np.ndarray, present: np.ndarray,
                   max_cells: float = MAX_STEP_METRES / occ3d.GRID.voxel_size) -> list[tuple[np.ndarray, np.ndarray]]:
    """The movable objects of ``present`` and their motion since ``previous`` (both ``X x Y x Z``
    labels in the present frame: the frame before moved into it). An object is a 6-connected
    component of one movable class; each is matched, nearest centroids first and one to one, to
    a component of the same class of ``previous`` at most ``max_cells`` away in x, y. Returns
    per matched object (its voxel indices ``3 x N``, its x, y displacement in cells, float)."""
    motions = []
    for label in occ3d.MOVABLE_CLASSES:
        mask_now, mask_before = present == label, previous == label
        if not mask_now.any() or not mask_before.any():
            continue
        now, count_now = ndimage.label(mask_now)
        before, count_before = ndimage.label(mask_before)
        centres_now, centres_before = _centres(now, count_now), _centres(before, count_before)
        boxes = ndimage.find_objects(now)
        distance = np.linalg.norm(centres_now[:, None] - centres_before[None], axis=2)
        taken_now, taken_before = set(), set()
        for flat in np.argsort(distance, axis=None):
            i, j = np.unravel_index(flat, distance.shape)
            if distance[i, j] > max_cells:
                break
            if i in taken_now or j in taken_before:
                continue
            taken_now.add(i)
            taken_before.add(j)
            local = np.nonzero(now[boxes[i]] == i + 1)
            voxels = tuple(index + box.start for index, box in zip(local, boxes[i]))
            motions.append((voxels, centres_now[i] - centres_before[j]))
    return motions


def extrapolate(present: np.ndarray, motions: list, steps: float) -> np.ndarray:
    """``present`` (``X x Y x Z`` labels) with every object of ``motions`` moved on by ``steps`` x
    its displacement (rounded to whole cells; translation only): its voxels freed, then painted at
    the new place (those leaving the grid dropped)."""
    out = present.copy()
    for voxels, _ in motions:
        out[voxels] = occ3d.FREE
    for voxels, displacement in motions:
        shift = np.rint(steps * displacement).astype(np.int64)
        x, y, z = voxels[0] + shift[0], voxels[1] + shift[1], voxels[2]
        inside = (x >= 0) & (x < present.shape[0]) & (y >= 0) & (y < present.shape[1])
        out[x[inside], y[inside], z[inside]] = present[voxels][inside]
    return out


def window_inputs(root, sequence_id: str, with_target: bool = True,
                  base: str = "static") -> list[dict[str, np.ndarray | float]]:
    """The inputs of every future step of window ``sequence_id`` of ``root``
    (``io.occ3d_root.Occ3DRoot``): per step ``frames``, ``base`` (of kind ``base``, one of
    ``BASES``), ``horizon`` (seconds from the present) and ``target`` (module docstring)."""
    if base not in BASES:
        raise ValueError(f"base {base!r}: expected one of {', '.join(BASES)}")
    tokens = root.frame_tokens(sequence_id)
    past = tokens[:root.num_past]
    past_labels = root.past(sequence_id)
    present = past_labels[-1]
    motions = None
    if base == "extrapolated" and len(past) > 1:
        motions = object_motions(move_to_frame(past_labels[-2], root.target_from_frame(past[-1], past[-2])), present)
        interval = root.timestamp(past[-1]) - root.timestamp(past[-2])
    items = []
    for future in tokens[root.num_past:]:
        moved = [move_to_frame(labels, root.target_from_frame(future, token), fill=UNKNOWN)
                 for labels, token in zip(past_labels, past)]
        if motions:
            ahead = (root.timestamp(future) - root.timestamp(past[-1])) / interval
            start = move_to_frame(extrapolate(present, motions, ahead), root.target_from_frame(future, past[-1]),
                                  fill=UNKNOWN)
        else:
            start = moved[-1].copy()
        unknown = start == UNKNOWN
        start[unknown] = present[unknown]
        item: dict[str, np.ndarray | float] = {
            "frames": np.stack([*moved, present]), "base": start,
            "horizon": (root.timestamp(future) - root.timestamp(past[-1])) * 1e-6}
        if with_target:
            item["target"] = root.frame(future).semantics
        items.append(item)
    return items
