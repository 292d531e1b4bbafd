"""The sensor rig: six nuScenes-like cameras and a 32-ring LIDAR_TOP, in the ego frame.

Extrinsics and intrinsics resemble nuScenes (front camera 1.7 m ahead and 1.5 m up with
f ~ 1266 px at 1600 x 900, side cameras at +-55 deg, back-side cameras at +-110 deg, a back
camera at 180 deg with a wider field of view; LIDAR_TOP at (0.94, 0, 1.84) m with its x axis
pointing right, as in nuScenes). Intrinsics scale with the image size.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cam4docc import geometry as geo

# Camera axes (x right, y down, z forward) expressed in the ego frame (x forward, y left, z up).
_EGO_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
FULL_SIZE = (900, 1600)  # (H, W) of the intrinsics below


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    channel: str
    translation: tuple[float, float, float]  # ego frame, metres
    yaw_deg: float  # optical axis heading in the ego frame
    focal: float  # pixels at 1600 x 900
    principal: tuple[float, float]  # (cx, cy) pixels at 1600 x 900

    def intrinsic(self, image_size: tuple[int, int]) -> np.ndarray:
        """3 x 3 intrinsics for an image of ``image_size`` = (H, W) pixels."""
        sy, sx = image_size[0] / FULL_SIZE[0], image_size[1] / FULL_SIZE[1]
        return np.array([[self.focal * sx, 0, self.principal[0] * sx], [0, self.focal * sy, self.principal[1] * sy],
                         [0, 0, 1.0]])

    def ego_from_camera(self) -> np.ndarray:
        """4 x 4 ego_from_camera."""
        return geo.make_transform(geo.yaw_to_matrix(np.deg2rad(self.yaw_deg)) @ _EGO_FROM_OPTICAL, self.translation)

    @property
    def time_offset_us(self) -> int:
        """Capture time relative to the LiDAR key frame (the spinning LiDAR, 20 Hz, triggers each
        camera as it sweeps past): within +-25 ms."""
        return int(round(float(geo.wrap_angle(np.deg2rad(self.yaw_deg))) / (2 * np.pi) * 50_000))


CAMERAS = (
    CameraSpec("CAM_FRONT", (1.70, 0.016, 1.51), 0.0, 1266.4, (816.3, 491.5)),
    CameraSpec("CAM_FRONT_RIGHT", (1.55, -0.49, 1.50), -55.0, 1260.8, (807.9, 495.3)),
    CameraSpec("CAM_FRONT_LEFT", (1.52, 0.49, 1.51), 55.0, 1272.6, (826.6, 479.8)),
    CameraSpec("CAM_BACK", (0.03, 0.0, 1.57), 180.0, 809.2, (829.2, 481.8)),
    CameraSpec("CAM_BACK_LEFT", (1.04, 0.48, 1.56), 110.0, 1256.7, (792.1, 492.8)),
    CameraSpec("CAM_BACK_RIGHT", (1.03, -0.48, 1.56), -110.0, 1259.5, (807.3, 501.2)),
)
CAMERA_CHANNELS = tuple(camera.channel for camera in CAMERAS)

LIDAR_CHANNEL = "LIDAR_TOP"
LIDAR_TRANSLATION = (0.943713, 0.0, 1.84023)
LIDAR_YAW_DEG = -90.0  # lidar x = ego -y (right), lidar y = ego x (forward)
LIDAR_RINGS = 32
LIDAR_ELEVATION_DEG = (-30.67, 10.67)


def ego_from_lidar() -> np.ndarray:
    """4 x 4 ego_from_lidar of LIDAR_TOP."""
    return geo.make_transform(geo.yaw_to_matrix(np.deg2rad(LIDAR_YAW_DEG)), LIDAR_TRANSLATION)


def lidar_directions(azimuth_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions ``(32 * A) x 3`` in the LIDAR_TOP frame and their ring index ``32 * A``
    (0 = the highest beam)."""
    elevation = np.deg2rad(np.linspace(LIDAR_ELEVATION_DEG[1], LIDAR_ELEVATION_DEG[0], LIDAR_RINGS))
    azimuth = np.linspace(-np.pi, np.pi, azimuth_steps, endpoint=False)
    el, az = np.meshgrid(elevation, azimuth, indexing="ij")
    directions = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    rings = np.repeat(np.arange(LIDAR_RINGS), azimuth_steps)
    return directions, rings
