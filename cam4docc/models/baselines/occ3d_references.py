"""Reference forecasts of the Occ3D protocol's occupancy-input track (the forecaster sees the
ground-truth past occupancy), from a built Occ3D root (``io.occ3d_root.Occ3DRoot``). Each returns
one window's forecast ``Nf x X x Y x Z`` uint8, step k in future frame k's own ego frame.

- ``copy-present``: the present frame's labels copied to every future step as they are, in the
  present frame: OccWorld's own copy baseline (``TransVQVAE`` with ``without_all``), what a
  forecaster scores by ignoring both the scene's motion and its own.
- ``static-ego``: the present labels moved into each future frame with the ego poses (an oracle of
  the ego's motion; the world held still).
- ``constant-velocity``: as ``static-ego``, but each annotated box's voxels (the present's voxels
  inside it) move with the box at the velocity and yaw rate of its last two annotations (present
  and the key frame before; a box seen first at the present stands still), and the voxels they
  leave become free. An oracle of the ego's motion and of the boxes.
"""

from __future__ import annotations

import numpy as np

from cam4docc import geometry as geo
from cam4docc import occ3d
from cam4docc.io.occ3d import move_to_frame

REFERENCES = {
    "copy-present": "the present frame's labels at every step, not moved (OccWorld's copy baseline)",
    "static-ego": "the present frame's labels moved into each future frame with the ego poses",
    "constant-velocity": "static-ego, with each box's voxels moved at its last velocity and yaw rate",
}


def reference_forecast(root, sequence_id: str, method: str) -> np.ndarray:
    """Forecast ``Nf x X x Y x Z`` uint8 of ``method`` (``REFERENCES``) for one window of ``root``."""
    if method not in REFERENCES:
        raise ValueError(f"unknown reference forecast {method!r} (known: {', '.join(REFERENCES)})")
    tokens = root.frame_tokens(sequence_id)
    present_token, future_tokens = tokens[root.num_past - 1], tokens[root.num_past:]
    present, boxes = root.frame(present_token, with_boxes=True)
    if method == "copy-present":
        return np.repeat(present.semantics[None], len(future_tokens), axis=0)
    if method == "static-ego":
        return np.stack([move_to_frame(present.semantics, root.target_from_frame(token, present_token))
                         for token in future_tokens])
    return _constant_velocity(root, tokens, present.semantics, boxes)


def _box_pose(centre, quaternion) -> np.ndarray:
    return geo.make_transform(geo.quaternion_to_matrix(quaternion), centre)


def _constant_velocity(root, tokens: list[str], semantics: np.ndarray, boxes) -> np.ndarray:
    present_token = tokens[root.num_past - 1]
    global_from_present = root.global_from_ego(present_token)
    grid = occ3d.GRID
    occupied = np.flatnonzero(semantics.reshape(-1) != occ3d.FREE)
    centres = geo.transform_points(global_from_present, grid.index_to_centre(grid.unflatten(occupied)))
    owner = np.full(len(occupied), -1)  # the box whose movable-class voxel each is (-1: none, it stays)
    movable = np.isin(semantics.reshape(-1)[occupied], occ3d.MOVABLE_CLASSES)
    for b in range(len(boxes.centres)):
        inside = geo.points_in_box(centres, boxes.centres[b], boxes.sizes[b], geo.quaternion_to_matrix(
            boxes.rotations[b]))
        owner[inside & movable & (owner < 0)] = b
    # each box's last motion: its annotation at the key frame before the present, if any
    velocity = np.zeros((len(boxes.centres), 3))
    yaw_rate = np.zeros(len(boxes.centres))
    if root.num_past >= 2:
        _, previous = root.frame(tokens[root.num_past - 2], with_boxes=True)
        before = {token: i for i, token in enumerate(previous.instances)}
        dt = (root.timestamp(present_token) - root.timestamp(tokens[root.num_past - 2])) * 1e-6
        for b, token in enumerate(boxes.instances):
            if token in before and dt > 0:
                i = before[token]
                velocity[b] = (boxes.centres[b] - previous.centres[i]) / dt
                yaw_rate[b] = float(geo.wrap_angle(
                    geo.matrix_to_yaw(geo.quaternion_to_matrix(boxes.rotations[b]))
                    - geo.matrix_to_yaw(geo.quaternion_to_matrix(previous.rotations[i])))) / dt
    still = semantics.copy().reshape(-1)
    moving = owner >= 0
    still[occupied[moving]] = occ3d.FREE
    still = still.reshape(grid.shape)
    labels = semantics.reshape(-1)[occupied[moving]]
    forecasts = []
    for token in tokens[root.num_past:]:
        elapsed = (root.timestamp(token) - root.timestamp(present_token)) * 1e-6
        frame = move_to_frame(still, root.target_from_frame(token, present_token))
        ego_from_global = geo.invert_transform(root.global_from_ego(token))
        for b in np.unique(owner[moving]):
            mine = owner[moving] == b
            present_pose = _box_pose(boxes.centres[b], boxes.rotations[b])
            turn = geo.make_transform(geo.yaw_to_matrix(yaw_rate[b] * elapsed), np.zeros(3))
            future_pose = geo.make_transform(np.eye(3), boxes.centres[b] + velocity[b] * elapsed) @ turn @ \
                geo.make_transform(present_pose[:3, :3], np.zeros(3))
            moved = geo.transform_points(ego_from_global @ future_pose @ geo.invert_transform(present_pose),
                                         centres[moving][mine])
            index = grid.point_to_index(moved)
            keep = grid.in_range(index)
            frame.reshape(-1)[grid.flatten(index[keep])] = labels[mine][keep]
        forecasts.append(frame)
    return np.stack(forecasts)
