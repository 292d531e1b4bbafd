"""Render one synthetic scene and describe it in nuScenes v1.0 records.

``render_scene`` writes the scene's sensor files (camera JPEGs, LIDAR_TOP ``.pcd.bin``,
nuScenes-Occupancy ``.npy``, the map PNG) under the dataroot and returns its rows of the 13
nuScenes tables; ``generate`` merges the scenes' rows and writes the JSON tables.
"""

from __future__ import annotations

import datetime
import hashlib
import io
import time
from pathlib import Path

import numpy as np
from PIL import Image

from cam4docc import geometry as geo
from cam4docc.io.atomic import atomic_path, atomic_write_bytes
from cam4docc.synthetic import catalog as cat
from cam4docc.synthetic import sensors
from cam4docc.synthetic.occupancy import voxelise_frame
from cam4docc.synthetic.render import render_camera, render_lidar
from cam4docc.synthetic.world import SceneWorld

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
OCCUPANCY_DIR = "nuScenes-Occupancy"


def token(*parts) -> str:
    """A deterministic 32-hex-digit token from its parts."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def static_tables() -> dict[str, list[dict]]:
    """The scene-independent tables: category, attribute, visibility, sensor."""
    return {
        "category": [{"token": token("category", name), "name": name, "description": text}
                     for name, text in cat.CATEGORIES],
        "attribute": [{"token": token("attribute", name), "name": name, "description": text}
                      for name, text in cat.ATTRIBUTES],
        "visibility": [{"token": t, "level": level, "description": text} for t, level, text in cat.VISIBILITY_LEVELS],
        "sensor": [{"token": token("sensor", channel), "channel": channel, "modality": "camera"}
                   for channel in sensors.CAMERA_CHANNELS]
        + [{"token": token("sensor", sensors.LIDAR_CHANNEL), "channel": sensors.LIDAR_CHANNEL, "modality": "lidar"}],
    }


def occupancy_path(scene_token: str, lidar_token: str) -> str:
    """Path of a key frame's nuScenes-Occupancy file, relative to the dataroot."""
    return f"{OCCUPANCY_DIR}/scene_{scene_token}/occupancy/{lidar_token}.npy"


def _pose_record(record_token: str, transform: np.ndarray, timestamp: int) -> dict:
    return {
        "token": record_token,
        "timestamp": timestamp,
        "rotation": geo.matrix_to_quaternion(transform[:3, :3]).tolist(),
        "translation": transform[:3, 3].tolist(),
    }


def _write_jpeg(path, image: np.ndarray, quality: int) -> None:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=quality, subsampling=0)
    atomic_write_bytes(path, buffer.getvalue())


def _write_map(path, world: SceneWorld) -> None:
    """Bird's-eye driveable-area mask of the scene (2 m per pixel, north up)."""
    x0, y0, x1, y1 = world.road.focus
    gx, gy = np.arange(x0, x1, 2.0), np.arange(y1, y0, -2.0)
    nodes = np.stack(np.meshgrid(gx, gy, indexing="xy"), -1).reshape(-1, 2)
    mask = (world.road.classify(nodes) == cat.DRIVEABLE).reshape(len(gy), len(gx))
    buffer = io.BytesIO()
    Image.fromarray((mask * 255).astype(np.uint8)).save(buffer, format="PNG")
    atomic_write_bytes(path, buffer.getvalue())


def _attribute(world: SceneWorld, agent_index: int, t: float) -> list[str]:
    agent = world.agents[agent_index]
    kind = cat.KINDS[agent.kind]
    moving = np.linalg.norm(agent.trajectory.velocity(t)) > 0.3
    if moving:
        name = kind.moving_attribute
    elif kind.still_attribute == "vehicle.parked" and agent.motion != "parked":
        name = "vehicle.stopped"
    else:
        name = kind.still_attribute
    return [token("attribute", name)] if name else []


def _tick(seconds: dict[str, float], stage: str, since: float) -> float:
    now = time.perf_counter()
    seconds[stage] += now - since
    return now


class _SceneWriter:
    """Writes one scene's sensor files and collects its table rows, key frame by key frame.
    One generator draws every random number in a fixed order, so a seed gives the same files."""

    def __init__(self, world: SceneWorld, seed: int, dataroot: Path, grid: geo.VoxelGrid):
        self.world, self.seed, self.dataroot, self.grid = world, seed, dataroot, grid
        self.opts = world.options
        self.rng = np.random.default_rng([seed, world.index, 0xCA3])
        self.tables: dict[str, list[dict]] = {name: [] for name in TABLES}
        self.scene_token = token(seed, "scene", world.name)
        self.sample_tokens = [token(seed, "sample", world.name, k) for k in range(self.opts.frames_per_scene)]
        start = datetime.datetime.fromtimestamp(world.start_timestamp / 1e6, datetime.timezone.utc)
        self.logfile = f"n008-{start:%Y-%m-%d-%H-%M-%S}-0400"
        self.ego_from_lidar = sensors.ego_from_lidar()
        self.directions, self.rings = sensors.lidar_directions(self.opts.lidar_azimuth_steps)
        # the annotated objects: static structures of an annotated category, and every agent
        self.annotated = [i for i, kind in enumerate(world.static_kinds) if cat.KINDS[kind].category]
        self.annotated += [world.num_static + a for a in range(len(world.agents))]
        self.tracks: dict[int, list[dict]] = {}
        self.previous_data: dict[str, dict] = {}
        self.seconds = {"lidar": 0.0, "occupancy": 0.0, "cameras": 0.0}
        self.log_and_map(start)
        self.calib = self.calibration()

    def log_and_map(self, start: datetime.datetime) -> None:
        world, seed = self.world, self.seed
        log_token, map_token = token(seed, "log", world.name), token(seed, "map", world.name)
        self.tables["log"].append({"token": log_token, "logfile": self.logfile, "vehicle": "n008",
                                   "date_captured": f"{start:%Y-%m-%d}", "location": world.location})
        map_file = f"maps/{map_token}.png"
        _write_map(self.dataroot / map_file, world)
        self.tables["map"].append({"token": map_token, "log_tokens": [log_token], "category": "semantic_prior",
                                   "filename": map_file})

    def calibration(self) -> dict[str, str]:
        """channel -> calibrated_sensor token, with the rows of the six cameras and the LiDAR."""
        calib = {}
        sensors_ = [(camera.channel, camera.ego_from_camera(), camera.intrinsic(self.opts.image_size).tolist())
                    for camera in sensors.CAMERAS] + [(sensors.LIDAR_CHANNEL, self.ego_from_lidar, [])]
        for channel, transform, intrinsic in sensors_:
            calib[channel] = token(self.seed, "calibrated_sensor", self.world.name, channel)
            self.tables["calibrated_sensor"].append(
                {
                    "token": calib[channel],
                    "sensor_token": token("sensor", channel),
                    "translation": transform[:3, 3].tolist(),
                    "rotation": geo.matrix_to_quaternion(transform[:3, :3]).tolist(),
                    "camera_intrinsic": intrinsic,
                }
            )
        return calib

    def key_frame(self, k: int) -> int:
        """Key frame ``k``: its sample, sensor files and annotations; returns how many objects it annotates."""
        opts = self.opts
        # Real key frames are ~0.5 s apart with a few ms of jitter; none for constant-velocity
        # worlds, so that a constant-velocity forecast over key frames is exact there.
        jitter = 0.0 if (k == 0 or opts.constant_velocity) else self.rng.uniform(-0.004, 0.004)
        t_key = opts.key_frame_interval * k + jitter
        timestamp = self.world.start_timestamp + int(round(t_key * 1e6))
        self.tables["sample"].append({
            "token": self.sample_tokens[k], "timestamp": timestamp, "scene_token": self.scene_token,
            "prev": self.sample_tokens[k - 1] if k else "",
            "next": self.sample_tokens[k + 1] if k + 1 < opts.frames_per_scene else ""})
        boxes = self.world.boxes_at(t_key)
        global_from_lidar = self.world.ego_transform(t_key) @ self.ego_from_lidar
        lidar_record, lidar_points = self.lidar_and_occupancy(k, t_key, timestamp, boxes)
        camera_records, own, seen = self.cameras(k, t_key, timestamp, len(boxes))
        self.sample_data(k, [lidar_record, *camera_records])
        return self.annotate(k, t_key, boxes, global_from_lidar, lidar_points, own, seen)

    def lidar_and_occupancy(self, k: int, t_key: float, timestamp: int, boxes) -> tuple[tuple, np.ndarray]:
        """The LiDAR sweep and the nuScenes-Occupancy file at the key frame's instant: its
        sample_data record and the LiDAR points per box."""
        world, opts, clock = self.world, self.opts, time.perf_counter()
        global_from_ego = world.ego_transform(t_key)
        global_from_lidar = global_from_ego @ self.ego_from_lidar
        points, hit = render_lidar(boxes, world.road, global_from_lidar, self.directions, self.rings, opts.lidar_range,
                                   self.rng)
        lidar_points = np.bincount(hit[hit >= 0], minlength=len(boxes))
        channel = sensors.LIDAR_CHANNEL
        lidar_file = f"samples/{channel}/{self.logfile}__{channel}__{timestamp}.pcd.bin"
        atomic_write_bytes(self.dataroot / lidar_file, points.astype(np.float32).tobytes())
        lidar_token = token(self.seed, "sample_data", world.name, k, channel)
        clock = _tick(self.seconds, "lidar", clock)
        rows = voxelise_frame(boxes, world.num_static, world.road, global_from_lidar, self.grid, self.rng,
                              opts.noise_voxels)
        with atomic_path(self.dataroot / occupancy_path(self.scene_token, lidar_token)) as tmp:
            with open(tmp, "wb") as handle:
                np.save(handle, rows)
        _tick(self.seconds, "occupancy", clock)
        return (channel, lidar_token, lidar_file, "pcd", 0, 0, timestamp, global_from_ego), lidar_points

    def cameras(
        self, k: int, t_key: float, timestamp: int, num_boxes: int
    ) -> tuple[list[tuple], np.ndarray, np.ndarray]:
        """The six camera images, each at its own capture time and ego pose: their sample_data
        records, and per box its own pixel area and its visible pixels (summed over cameras)."""
        world, opts, clock = self.world, self.opts, time.perf_counter()
        own, seen = np.zeros(num_boxes), np.zeros(num_boxes)
        height, width = opts.image_size
        records = []
        for camera in sensors.CAMERAS:
            t_camera = t_key + camera.time_offset_us * 1e-6
            camera_timestamp = timestamp + camera.time_offset_us
            camera_ego = world.ego_transform(t_camera)
            result = render_camera(world.boxes_at(t_camera), world.road, camera_ego @ camera.ego_from_camera(),
                                   camera.intrinsic(opts.image_size), opts.image_size, opts.camera_far)
            own += result.own_pixels
            seen += np.bincount(result.box_index[result.box_index >= 0], minlength=num_boxes)
            image_file = f"samples/{camera.channel}/{self.logfile}__{camera.channel}__{camera_timestamp}.jpg"
            _write_jpeg(self.dataroot / image_file, result.image, opts.jpeg_quality)
            records.append((camera.channel, token(self.seed, "sample_data", world.name, k, camera.channel), image_file,
                            "jpg", width, height, camera_timestamp, camera_ego))
        _tick(self.seconds, "cameras", clock)
        return records, own, seen

    def sample_data(self, k: int, records: list[tuple]) -> None:
        """The ego_pose and sample_data rows of key frame ``k``, linked to each channel's previous one."""
        for channel, data_token, filename, fileformat, w, h, data_timestamp, ego in records:
            ego_token = token(self.seed, "ego_pose", self.world.name, k, channel)
            self.tables["ego_pose"].append(_pose_record(ego_token, ego, data_timestamp))
            previous = self.previous_data.get(channel)
            row = {
                "token": data_token,
                "sample_token": self.sample_tokens[k],
                "ego_pose_token": ego_token,
                "calibrated_sensor_token": self.calib[channel],
                "timestamp": data_timestamp,
                "fileformat": fileformat,
                "is_key_frame": True,
                "height": h,
                "width": w,
                "filename": filename,
                "prev": previous["token"] if previous else "",
                "next": "",
            }
            if previous:
                previous["next"] = data_token
            self.previous_data[channel] = row
            self.tables["sample_data"].append(row)

    def annotate(self, k: int, t_key: float, boxes, global_from_lidar: np.ndarray, lidar_points: np.ndarray,
                 own: np.ndarray, seen: np.ndarray) -> int:
        """Annotations of the objects near the ego at key frame ``k``; returns their number."""
        world, opts, seed = self.world, self.opts, self.seed
        distance = np.linalg.norm(boxes.centres[:, :2] - global_from_lidar[:2, 3], axis=1)
        count = 0
        for i in self.annotated:
            if distance[i] > opts.annotation_radius:
                continue
            if not opts.annotate_unseen and lidar_points[i] == 0 and seen[i] == 0:
                continue  # like nuScenes: only objects some sensor saw (a hole in the track)
            fraction = seen[i] / own[i] if own[i] > 0 else 0.0
            attributes = _attribute(world, i - world.num_static, t_key) if i >= world.num_static else []
            self.tracks.setdefault(i, []).append({
                "sample_token": self.sample_tokens[k], "instance_token": token(seed, "instance", world.name, i),
                "visibility_token": cat.visibility_token(fraction), "attribute_tokens": attributes,
                "translation": boxes.centres[i].tolist(), "size": boxes.sizes[i].tolist(),
                "rotation": geo.yaw_to_quaternion(float(boxes.yaws[i])).tolist(),
                "num_lidar_pts": int(lidar_points[i]), "num_radar_pts": 0, "_frame": k})
            count += 1
        return count

    def instances(self) -> int:
        """The instance and sample_annotation rows of every track, a few with one annotation
        dropped (a gap, as nuScenes has them); returns the number of gaps."""
        world, seed = self.world, self.seed
        kinds = world.static_kinds + [agent.kind for agent in world.agents]
        gaps = 0
        for i, track in self.tracks.items():
            if len(track) >= 3 and self.rng.random() < self.opts.gap_fraction:
                del track[int(self.rng.integers(1, len(track) - 1))]  # never the first or the last
                gaps += 1
            for annotation in track:
                annotation["token"] = token(seed, "sample_annotation", world.name, i, annotation.pop("_frame"))
            for n, annotation in enumerate(track):
                annotation["prev"] = track[n - 1]["token"] if n else ""
                annotation["next"] = track[n + 1]["token"] if n + 1 < len(track) else ""
            self.tables["sample_annotation"].extend(track)
            self.tables["instance"].append({"token": token(seed, "instance", world.name, i),
                                            "category_token": token("category", cat.KINDS[kinds[i]].category),
                                            "nbr_annotations": len(track), "first_annotation_token": track[0]["token"],
                                            "last_annotation_token": track[-1]["token"]})
        return gaps


def render_scene(world: SceneWorld, seed: int, dataroot, grid: geo.VoxelGrid | None = None) -> dict:
    """Render ``world`` into ``dataroot`` and return ``{"tables": {name: rows}, "stats": {...}}``."""
    opts = world.options
    writer = _SceneWriter(world, seed, Path(dataroot), grid or geo.VoxelGrid())
    objects_per_frame = [writer.key_frame(k) for k in range(opts.frames_per_scene)]
    gaps = writer.instances()
    writer.tables["scene"].append({"token": writer.scene_token, "name": world.name,
                                   "log_token": token(seed, "log", world.name),
                                   "description": f"synthetic scene {world.index} (cam4docc synth)",
                                   "nbr_samples": opts.frames_per_scene, "first_sample_token": writer.sample_tokens[0],
                                   "last_sample_token": writer.sample_tokens[-1]})
    stats = {"scene": world.name, "key_frames": opts.frames_per_scene, "agents": len(world.agents),
             "static_structures": world.num_static, "tracks": len(writer.tracks), "tracks_with_gap": gaps,
             "objects_per_key_frame": objects_per_frame, "seconds": {k: round(v, 3) for k, v in writer.seconds.items()}}
    return {"tables": writer.tables, "stats": stats}
