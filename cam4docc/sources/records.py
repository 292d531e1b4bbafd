"""Plain, typed records that every dataset source (nuScenes, Lyft, ...) yields.

A source adapter reads a dataset through its own devkit and returns ``SceneRecord``s; the
builder never touches a devkit. All poses are 4 x 4 float64 ``a_from_b`` matrices
(``cam4docc.geometry`` conventions); all paths are relative to the source's dataroot.
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: Floats per point of a LiDAR file (nuScenes ``.pcd.bin``, Lyft ``.bin``): x, y, z, intensity,
#: ring, each float32; a file whose size is not a whole number of points is damaged.
LIDAR_POINT_FLOATS = 5
LIDAR_POINT_BYTES = 4 * LIDAR_POINT_FLOATS


@dataclasses.dataclass(frozen=True)
class BoxRecord:
    """One annotated box of one key frame, in the global frame."""

    annotation_token: str
    instance_token: str
    category: str  # the dataset's category name, e.g. "vehicle.car"
    visibility: int | None  # nuScenes visibility token 1..4 (0-40 %, ..., 80-100 %); None if unknown
    translation: np.ndarray  # (3,) box centre, metres, global frame
    size: np.ndarray  # (3,) w, l, h metres
    rotation: np.ndarray  # (4,) quaternion w, x, y, z, box -> global
    num_lidar_pts: int


@dataclasses.dataclass(frozen=True)
class CameraRecord:
    """One camera image of one key frame."""

    token: str  # sample_data token
    channel: str  # CAM_FRONT, ...
    path: str
    width: int
    height: int
    timestamp: int  # microseconds
    intrinsic: np.ndarray  # 3 x 3
    ego_from_camera: np.ndarray  # 4 x 4
    global_from_ego: np.ndarray  # 4 x 4, the ego pose at this image's timestamp


@dataclasses.dataclass(frozen=True)
class KeyFrameRecord:
    """One key frame (nuScenes ``sample``) with its LIDAR_TOP pose, cameras and boxes."""

    sample_token: str
    index: int  # position in its scene, 0-based
    timestamp: int  # microseconds
    lidar_token: str  # LIDAR_TOP sample_data token
    lidar_path: str
    global_from_ego: np.ndarray  # 4 x 4, ego pose at the LIDAR_TOP timestamp
    ego_from_lidar: np.ndarray  # 4 x 4
    cameras: tuple[CameraRecord, ...]
    boxes: tuple[BoxRecord, ...]
    occupancy_path: str | None = None  # nuScenes-Occupancy file (absolute), if any

    @property
    def global_from_lidar(self) -> np.ndarray:
        return self.global_from_ego @ self.ego_from_lidar


@dataclasses.dataclass(frozen=True)
class SceneRecord:
    """One scene: its key frames in time order."""

    token: str
    name: str
    split: str  # "train" | "val" | ...
    frames: tuple[KeyFrameRecord, ...]
