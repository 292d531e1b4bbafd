"""Instances of a sequence: scene tracks, gap filling, the three validity rules, present-frame boxes.

Pure functions over ``cam4docc.sources.records``: no devkit here.

- ``scene_tracks``: each GMO instance's boxes per key frame of a scene, with the gaps between
  two annotations filled at constant velocity (position linear in time, yaw along the
  shorter arc, size linear); once per scene, shared by all its windows.
- ``window_instances``: the tracks seen in one window, moved into the present LIDAR_TOP frame
  and checked against the paper's rules; the valid ones get ids 1..K in a fixed order.
"""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np

from cam4docc import geometry
from cam4docc.builder.classes import gmo_class
from cam4docc.builder.config import BuildConfig
from cam4docc.builder.sequences import Window
from cam4docc.sources.records import SceneRecord

#: Reasons an instance is dropped, as counted in the build summary.
DROP_FUTURE, DROP_VISIBILITY, DROP_RANGE = "first_seen_in_future", "low_visibility_newcomer", "left_range"


@dataclasses.dataclass(frozen=True)
class TrackBox:
    """One box of a track, global frame: ``centre`` (3,) m, ``rotation`` 3 x 3 box -> global,
    ``size`` (w, l, h) m; ``visibility`` None when unknown or interpolated."""

    centre: np.ndarray
    rotation: np.ndarray
    size: np.ndarray
    visibility: int | None
    interpolated: bool


@dataclasses.dataclass
class Track:
    """One GMO instance over a scene: ``boxes[frame_index]`` for the frames where it exists."""

    instance_token: str
    category: str
    gmo_class: str
    boxes: dict[int, TrackBox]


@dataclasses.dataclass(frozen=True)
class PresentBox:
    """A box in the present LIDAR_TOP frame: ``centre`` (3,) m, ``rotation`` 3 x 3, ``size`` (w, l, h) m."""

    centre: np.ndarray
    rotation: np.ndarray
    size: np.ndarray


@dataclasses.dataclass
class WindowInstance:
    """A valid instance of one window: ``id`` 1..K, ``boxes[t]`` for t = -Np..Nf where it
    exists, ``labelled`` = the output frames t >= 0 whose labels contain it."""

    id: int
    track: Track
    boxes: dict[int, PresentBox]
    labelled: tuple[int, ...]

    @property
    def first_t(self) -> int:
        return min(self.boxes)

    @property
    def last_t(self) -> int:
        return max(self.boxes)


# --------------------------------------------------------------------------- scene tracks
def scene_tracks(scene: SceneRecord, include_emergency: bool = True) -> list[Track]:
    """GMO tracks of a scene, sorted by instance token, gaps filled at constant velocity.

    Each box's pose comes from its record (global frame); a gap between the annotations at
    key frames a < b is filled at every frame k in between with fraction
    ``(timestamp_k - timestamp_a) / (timestamp_b - timestamp_a)``."""
    tracks: dict[str, Track] = {}
    for frame in scene.frames:
        for box in frame.boxes:
            name = gmo_class(box.category, include_emergency)
            if name is None:
                continue
            track = tracks.setdefault(box.instance_token, Track(box.instance_token, box.category, name, {}))
            if frame.index in track.boxes:
                raise ValueError(
                    f"scene {scene.name}: instance {box.instance_token} has two boxes in key frame {frame.index}"
                )
            track.boxes[frame.index] = TrackBox(
                centre=np.asarray(box.translation, dtype=np.float64),
                rotation=geometry.quaternion_to_matrix(box.rotation),
                size=np.asarray(box.size, dtype=np.float64),
                visibility=box.visibility,
                interpolated=False,
            )
    timestamps = {frame.index: frame.timestamp for frame in scene.frames}
    for track in tracks.values():
        _fill_gaps(track, timestamps)
    return [tracks[token] for token in sorted(tracks)]


def interpolate_box(box0: TrackBox, box1: TrackBox, fraction: float) -> TrackBox:
    """The box a ``fraction`` (0..1) of the way from ``box0`` to ``box1`` at constant velocity:
    centre and size linear, yaw along the shorter arc (the result has no pitch or roll)."""
    yaw0 = float(geometry.matrix_to_yaw(box0.rotation))
    yaw1 = float(geometry.matrix_to_yaw(box1.rotation))
    return TrackBox(
        centre=box0.centre + fraction * (box1.centre - box0.centre),
        rotation=geometry.yaw_to_matrix(geometry.interpolate_yaw(yaw0, yaw1, fraction)),
        size=box0.size + fraction * (box1.size - box0.size),
        visibility=None,
        interpolated=True,
    )


def _fill_gaps(track: Track, timestamps: dict[int, int]) -> None:
    annotated = sorted(track.boxes)
    for a, b in zip(annotated[:-1], annotated[1:]):
        for k in range(a + 1, b):
            span = timestamps[b] - timestamps[a]
            fraction = (timestamps[k] - timestamps[a]) / span if span > 0 else (k - a) / (b - a)
            track.boxes[k] = interpolate_box(track.boxes[a], track.boxes[b], fraction)


# --------------------------------------------------------------------------- one window
def window_instances(
    tracks: list[Track], window: Window, present_from_global: np.ndarray, config: BuildConfig
) -> tuple[list[WindowInstance], Counter]:
    """The valid instances of a window, with boxes in the present frame, and the count of
    dropped instances per reason (``DROP_*``).

    Rules, in this order: (2) first seen at t > 0; (1) no annotation at t <= 0 reaches
    ``config.min_visibility`` (unknown visibility passes); (3) the box centre is outside the
    grid at an output frame t = 0..Nf (``range_rule``: drop the instance, or only that frame).
    Ids 1..K follow (first_t, instance token)."""
    lower, upper = np.asarray(config.grid.lower), np.asarray(config.grid.upper)
    present_rotation = present_from_global[:3, :3]
    kept, dropped = [], Counter()
    for track in tracks:
        frames = {k - window.present: track.boxes[k] for k in window.frame_indices if k in track.boxes}
        if not frames or max(frames) < 0:
            continue  # not in the output frames: it has no labels to be valid or invalid for
        if min(frames) > 0:
            dropped[DROP_FUTURE] += 1
            continue
        seen = [b.visibility for t, b in frames.items() if t <= 0 and not b.interpolated]
        if seen and all(v is not None and v < config.min_visibility for v in seen):
            dropped[DROP_VISIBILITY] += 1
            continue
        boxes = {
            t: PresentBox(
                centre=geometry.transform_points(present_from_global, box.centre[None])[0],
                rotation=present_rotation @ box.rotation,
                size=box.size,
            )
            for t, box in frames.items()
        }
        inside = {t: bool(np.all((b.centre >= lower) & (b.centre < upper))) for t, b in boxes.items() if t >= 0}
        if config.range_rule == "instance" and not all(inside.values()):
            dropped[DROP_RANGE] += 1
            continue
        labelled = tuple(t for t in sorted(inside) if inside[t])
        if not labelled:
            dropped[DROP_RANGE] += 1
            continue
        kept.append((min(frames), track.instance_token, track, boxes, labelled))
    kept.sort(key=lambda item: item[:2])
    instances = [WindowInstance(i + 1, track, boxes, labelled) for i, (_, _, track, boxes, labelled) in enumerate(kept)]
    return instances, dropped
