"""The synthetic world in the Occ3D-nuScenes layout: ``<dataroot>/gts/<scene name>/<sample
token>/labels.npz`` for every key frame, from the world's own geometry.

``semantics``: the world's boxes and ground voxelised (as its nuScenes-Occupancy files,
``synthetic.occupancy.voxelise_frame``, without noise voxels) on Occ3D's grid (``cam4docc.occ3d``)
in the key frame's ego frame; its OpenOccupancy ids are Occ3D's 0..16, every other voxel 17
(free). The masks are cast as Occ3D casts them, on the labelled voxels: ``mask_lidar`` holds the
voxels the LIDAR_TOP beams (32 rings, ``lidar_azimuth`` columns) pass through up to and including
the first occupied voxel they reach; ``mask_camera`` the same for rays from each of the six
cameras through a ``camera_rays`` pixel lattice. Rays are marched at half a voxel, so a ray may
slip past the corner of a voxel it only grazes.

The key frames' times and ego poses are read from the written nuScenes tables (the LIDAR_TOP
sample_data's ego pose), so the labels sit exactly where a nuScenes reader puts the frames.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cam4docc import geometry as geo
from cam4docc import occ3d
from cam4docc.io.occ3d import Occ3DLabels, write_labels
from cam4docc.synthetic import sensors
from cam4docc.synthetic.occupancy import voxelise_frame
from cam4docc.synthetic.world import SceneWorld

#: The folder of the Occ3D tree inside the dataroot (as Occ3D-nuScenes ships it).
GTS_DIR = "gts"
MARCH_BLOCK = 16  # samples per ray marched at once


def labels_file(gts_root, scene_name: str, sample_token: str) -> Path:
    return Path(gts_root) / scene_name / sample_token / "labels.npz"


def observed_voxels(occupied: np.ndarray, origins: np.ndarray, directions: np.ndarray,
                    grid: geo.VoxelGrid = occ3d.GRID) -> np.ndarray:
    """Voxels ``X x Y x Z`` bool that rays pass through up to and including the first voxel of
    ``occupied`` (X x Y x Z bool) they reach. ``origins`` R x 3 (inside the grid) and unit
    ``directions`` R x 3 in the grid's frame (metres); each ray is sampled every half voxel until
    it hits or leaves the grid, a block of ``MARCH_BLOCK`` samples at a time for the rays still going."""
    shape = np.asarray(grid.shape)
    step = grid.voxel_size / 2
    occupied_flat = occupied.reshape(-1)
    seen = np.zeros(grid.num_voxels, bool)
    origins = np.asarray(origins, np.float64)
    directions = np.asarray(directions, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):  # (axis-parallel rays: no exit on that axis)
        bounds = np.where(directions > 0, np.asarray(grid.upper), np.asarray(grid.lower))
        exits = np.where(directions != 0, (bounds - origins) / directions, np.inf).min(axis=1)
    active = np.arange(len(origins))
    start = 0
    while len(active):
        distances = (start + np.arange(MARCH_BLOCK) + 0.5) * step
        points = origins[active, None, :] + directions[active, None, :] * distances[None, :, None]
        index = grid.point_to_index(points.reshape(-1, 3)).reshape(len(active), MARCH_BLOCK, 3)
        inside = np.all((index >= 0) & (index < shape), axis=-1) & (distances[None, :] < exits[active, None])
        flat = grid.flatten(np.clip(index, 0, shape - 1).reshape(-1, 3)).reshape(inside.shape)
        hit = inside & occupied_flat[flat]
        stopped = hit.any(axis=1)
        first = np.where(stopped, hit.argmax(axis=1), MARCH_BLOCK)
        keep = inside & (np.arange(MARCH_BLOCK)[None, :] <= first[:, None])
        seen[flat[keep]] = True
        start += MARCH_BLOCK
        active = active[~stopped & (exits[active] > start * step)]
    return seen.reshape(grid.shape)


def camera_rays(image_size: tuple[int, int], lattice: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Origins and unit directions (ego frame) of rays through a ``lattice`` (rows, columns) of
    pixel centres of each of the six cameras at ``image_size`` (H, W)."""
    height, width = image_size
    v, u = np.meshgrid((np.arange(lattice[0]) + 0.5) * height / lattice[0],
                       (np.arange(lattice[1]) + 0.5) * width / lattice[1], indexing="ij")
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
    origins, directions = [], []
    for camera in sensors.CAMERAS:
        ego_from_camera = camera.ego_from_camera()
        rays = pixels @ np.linalg.inv(camera.intrinsic(image_size)).T
        rays = rays @ ego_from_camera[:3, :3].T
        directions.append(rays / np.linalg.norm(rays, axis=1, keepdims=True))
        origins.append(np.broadcast_to(ego_from_camera[:3, 3], rays.shape))
    return np.concatenate(origins), np.concatenate(directions)


def lidar_rays(azimuth_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Origins and unit directions (ego frame) of the LIDAR_TOP beams (32 rings)."""
    directions, _ = sensors.lidar_directions(azimuth_steps)
    ego_from_lidar = sensors.ego_from_lidar()
    directions = directions @ ego_from_lidar[:3, :3].T
    return np.broadcast_to(ego_from_lidar[:3, 3], directions.shape), directions


def frame_labels(world: SceneWorld, t_key: float, global_from_ego: np.ndarray,
                 lidar: tuple[np.ndarray, np.ndarray], cameras: tuple[np.ndarray, np.ndarray]) -> Occ3DLabels:
    """One key frame's Occ3D labels (``Occ3DLabels``) at ``t_key`` s with ego pose ``global_from_ego``."""
    rows = voxelise_frame(world.boxes_at(t_key), world.num_static, world.road, global_from_ego, occ3d.GRID,
                          np.random.default_rng(0), noise_voxels=0)
    semantics = np.full(occ3d.SHAPE, occ3d.FREE, np.uint8)
    semantics[rows[:, 2], rows[:, 1], rows[:, 0]] = rows[:, 3]
    occupied = semantics != occ3d.FREE
    return Occ3DLabels(semantics, observed_voxels(occupied, *lidar), observed_voxels(occupied, *cameras))


def _key_frames(dataroot: Path, version: str) -> dict[str, list[tuple[str, int, np.ndarray]]]:
    """scene name -> [(sample token, timestamp, global_from_ego of its LIDAR_TOP)] in time order,
    read from the written nuScenes tables."""
    table = {name: json.loads((dataroot / version / f"{name}.json").read_text())
             for name in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor")}
    lidar_sensor = {s["token"] for s in table["sensor"] if s["channel"] == sensors.LIDAR_CHANNEL}
    lidar_calibration = {c["token"] for c in table["calibrated_sensor"] if c["sensor_token"] in lidar_sensor}
    poses = {p["token"]: p for p in table["ego_pose"]}
    lidar_of = {d["sample_token"]: d for d in table["sample_data"]
                if d["is_key_frame"] and d["calibrated_sensor_token"] in lidar_calibration}
    samples = {s["token"]: s for s in table["sample"]}
    frames = {}
    for scene in table["scene"]:
        token, rows = scene["first_sample_token"], []
        while token:
            pose = poses[lidar_of[token]["ego_pose_token"]]
            rows.append((token, int(samples[token]["timestamp"]), geo.pose_record_to_transform(pose, "ego_pose")))
            token = samples[token]["next"]
        frames[scene["name"]] = rows
    return frames


def write_occ3d_tree(dataroot, version: str, worlds: list[SceneWorld] | None = None,
                     camera_lattice: tuple[int, int] = (45, 80), lidar_azimuth: int = 720) -> dict:
    """Write ``<dataroot>/gts`` for the synthetic dataset in ``dataroot`` (``version``); the
    worlds are rebuilt from ``synth_config.json`` unless given (``write_worlds``' hand-made ones).
    Returns counts: key frames written, mean occupied and observed voxels per frame."""
    from cam4docc.config import from_dict
    from cam4docc.synthetic.layout import build_world
    from cam4docc.synthetic.world import WorldOptions

    dataroot = Path(dataroot)
    if worlds is None:
        config = json.loads((dataroot / "synth_config.json").read_text())
        options = from_dict(WorldOptions, config["options"])
        names = [scene["name"] for scene in json.loads((dataroot / version / "scene.json").read_text())]
        worlds = [build_world(config["seed"], i, options, name) for i, name in enumerate(sorted(names))]
    frames = _key_frames(dataroot, version)
    lidar = lidar_rays(lidar_azimuth)
    cameras = camera_rays(sensors.FULL_SIZE, camera_lattice)
    written, occupied, lidar_seen, camera_seen = 0, 0, 0, 0
    for world in worlds:
        for sample_token, timestamp, global_from_ego in frames[world.name]:
            labels = frame_labels(world, (timestamp - world.start_timestamp) * 1e-6, global_from_ego, lidar, cameras)
            write_labels(labels_file(dataroot / GTS_DIR, world.name, sample_token), labels)
            written += 1
            occupied += int((labels.semantics != occ3d.FREE).sum())
            lidar_seen += int(labels.mask_lidar.sum())
            camera_seen += int(labels.mask_camera.sum())
    per = max(written, 1)
    return {"key_frames": written, "occupied_per_frame": occupied / per, "mask_lidar_per_frame": lidar_seen / per,
            "mask_camera_per_frame": camera_seen / per}
