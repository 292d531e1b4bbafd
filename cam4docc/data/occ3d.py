"""Inputs of an occupancy-input forecaster on the Occ3D protocol, from a built Occ3D root.

For future step k of a window, everything is expressed in future frame k's own ego frame (where
the protocol scores it), with the ego poses of the root (known future poses, as the
``static-ego`` and ``constant-velocity`` references use them):

- ``frames``: ``(Np + 1) x X x Y x Z`` uint8: the Np input frames' ground-truth labels moved into
  frame k (``UNKNOWN`` = 18 where a voxel of frame k lies outside that input frame's grid), then
  the present frame's labels as they are (not moved: what copying the present shows);
- ``base``: ``X x Y x Z`` uint8, the present moved into frame k, its unknown voxels taken from the
  unmoved present (the forecast the network starts from);
- ``target``: frame k's labels (``X x Y x Z`` uint8), when the root has them.
"""

from __future__ import annotations

import numpy as np

from cam4docc import occ3d
from cam4docc.io.occ3d import move_to_frame

#: The id of a voxel that no input frame covers (after the 18 labels).
UNKNOWN = occ3d.NUM_LABELS
NUM_INPUT_IDS = occ3d.NUM_LABELS + 1


def window_inputs(root, sequence_id: str, with_target: bool = True) -> list[dict[str, np.ndarray | float]]:
    """The inputs of every future step of window ``sequence_id`` of ``root``
    (``io.occ3d_root.Occ3DRoot``): per step ``frames``, ``base``, ``horizon`` (seconds from the
    present) and ``target`` (module docstring)."""
    tokens = root.frame_tokens(sequence_id)
    past = tokens[:root.num_past]
    past_labels = root.past(sequence_id)
    present = past_labels[-1]
    items = []
    for future in tokens[root.num_past:]:
        moved = [move_to_frame(labels, root.target_from_frame(future, token), fill=UNKNOWN)
                 for labels, token in zip(past_labels, past)]
        base = moved[-1].copy()
        unknown = base == UNKNOWN
        base[unknown] = present[unknown]
        item: dict[str, np.ndarray | float] = {
            "frames": np.stack([*moved, present]), "base": base,
            "horizon": (root.timestamp(future) - root.timestamp(past[-1])) * 1e-6}
        if with_target:
            item["target"] = root.frame(future).semantics
        items.append(item)
    return items
