"""The nuScenes source adapter over the real devkit, on a tiny hand-written nuScenes folder.

``write_tiny_nuscenes`` is also used by tests/test_build_runner.py."""

import json

import imageio.v3 as iio
import numpy as np
import pytest

from cam4docc import geometry
from cam4docc.sources.nuscenes import CAMERA_CHANNELS, NuScenesSource, SourceError, occupancy_path

VERSION = "v1.0-tiny"
LIDAR_CALIBRATION = {"translation": [0.9, 0.0, 1.8], "rotation": list(geometry.yaw_to_quaternion(-np.pi / 2))}
INTRINSIC = [[500.0, 0.0, 32.0], [0.0, 500.0, 24.0], [0.0, 0.0, 1.0]]


def _camera_rotation(yaw):
    # camera z forward along the ego's heading `yaw`, x right, y down
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    return geometry.matrix_to_quaternion(np.stack([right, [0.0, 0.0, -1.0], forward], axis=1)).tolist()


def write_tiny_nuscenes(root, scenes, occ_root=None, splits=None):
    """Write a nuScenes ``VERSION`` folder under ``root``.

    ``scenes``: {scene name: list of frames}; a frame is {"ego": (x, y, yaw), "boxes": [(instance
    token, category, (x, y, z), (w, l, h), yaw, visibility)]} in the global frame. Every frame
    gets six 64 x 48 camera JPEGs and a LIDAR_TOP file; with ``occ_root``, an occupancy file with
    one road voxel under the ego and a car voxel per box centre (LiDAR-frame indices)."""
    tables = {name: [] for name in ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
                                    "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")}
    tables["visibility"] = [{"token": str(i), "level": lvl, "description": lvl}
                            for i, lvl in enumerate(["v0-40", "v40-60", "v60-80", "v80-100"], 1)]
    channels = ("LIDAR_TOP",) + CAMERA_CHANNELS
    for i, channel in enumerate(channels):
        tables["sensor"].append({"token": f"sensor-{channel}", "channel": channel,
                                 "modality": "lidar" if channel == "LIDAR_TOP" else "camera"})
        calibration = dict(LIDAR_CALIBRATION) if channel == "LIDAR_TOP" else {
            "translation": [1.0, 0.0, 1.5], "rotation": _camera_rotation(i * np.pi / 3), "camera_intrinsic": INTRINSIC}
        calibration.setdefault("camera_intrinsic", [])
        tables["calibrated_sensor"].append(
            {"token": f"cs-{channel}", "sensor_token": f"sensor-{channel}", **calibration}
        )
    tables["log"] = [{"token": "log0", "logfile": "log0", "vehicle": "v", "date_captured": "2026-01-01",
                      "location": "singapore-onenorth"}]
    (root / "maps").mkdir(parents=True, exist_ok=True)
    iio.imwrite(root / "maps" / "map0.png", np.zeros((4, 4), np.uint8))
    tables["map"] = [
        {"token": "map0", "log_tokens": ["log0"], "category": "semantic_prior", "filename": "maps/map0.png"}
    ]
    categories, instances = {}, {}
    image = np.full((48, 64, 3), 128, np.uint8)
    for name, frames in scenes.items():
        scene_token = f"tok-{name}"
        samples = [f"{name}-s{k}" for k in range(len(frames))]
        for k, frame in enumerate(frames):
            timestamp = 1_000_000 + 500_000 * k
            x, y, yaw = frame["ego"]
            sample = {"token": samples[k], "timestamp": timestamp, "scene_token": scene_token,
                      "prev": samples[k - 1] if k else "", "next": samples[k + 1] if k + 1 < len(frames) else ""}
            tables["sample"].append(sample)
            for c, channel in enumerate(channels):
                # each sensor has its own timestamp and ego pose: the car moved 0.1 m per camera
                dt = 0 if channel == "LIDAR_TOP" else 10_000 * c
                pose_token = f"{samples[k]}-pose-{channel}"
                tables["ego_pose"].append({"token": pose_token, "timestamp": timestamp + dt,
                                           "translation": [x + 0.1 * (c > 0) * c, y, 0.0],
                                           "rotation": list(geometry.yaw_to_quaternion(yaw))})
                folder = "samples/" + channel
                filename = f"{folder}/{samples[k]}.{'pcd.bin' if channel == 'LIDAR_TOP' else 'jpg'}"
                (root / folder).mkdir(parents=True, exist_ok=True)
                if channel == "LIDAR_TOP":
                    np.zeros((10, 5), np.float32).tofile(root / filename)
                else:
                    iio.imwrite(root / filename, image)
                tables["sample_data"].append({
                    "token": f"{samples[k]}-{channel}", "sample_token": samples[k], "ego_pose_token": pose_token,
                    "calibrated_sensor_token": f"cs-{channel}", "filename": filename,
                    "fileformat": "pcd" if channel == "LIDAR_TOP" else "jpg",
                    "width": 0 if channel == "LIDAR_TOP" else 64, "height": 0 if channel == "LIDAR_TOP" else 48,
                    "timestamp": timestamp + dt, "is_key_frame": True, "prev": "", "next": ""})
            for token, category, centre, size, box_yaw, visibility in frame["boxes"]:
                category_token = categories.setdefault(category, f"cat-{category}")
                instances.setdefault(token, {"token": token, "category_token": category_token, "nbr_annotations": 0,
                                             "first_annotation_token": "", "last_annotation_token": ""})
                tables["sample_annotation"].append({
                    "token": f"ann-{token}-{samples[k]}", "sample_token": samples[k], "instance_token": token,
                    "attribute_tokens": [], "visibility_token": str(visibility), "translation": list(centre),
                    "size": list(size), "rotation": list(geometry.yaw_to_quaternion(box_yaw)),
                    "num_lidar_pts": 5, "num_radar_pts": 0, "next": "", "prev": ""})
            if occ_root is not None:
                global_from_lidar = geometry.make_transform(
                    geometry.yaw_to_matrix(yaw), [x, y, 0.0]
                ) @ geometry.make_transform(LIDAR_CALIBRATION["rotation"], LIDAR_CALIBRATION["translation"])
                grid = geometry.VoxelGrid()
                points = [
                    geometry.transform_points(geometry.invert_transform(global_from_lidar), np.array([[x, y, 0.1]]))[0]
                ]
                points += [geometry.transform_points(geometry.invert_transform(global_from_lidar), np.array([b[2]]))[0]
                           for b in frame["boxes"]]
                index = grid.point_to_index(np.array(points))
                cls = [11] + [4] * len(frame["boxes"])
                path = occupancy_path(occ_root, scene_token, f"{samples[k]}-LIDAR_TOP")
                path.parent.mkdir(parents=True, exist_ok=True)
                np.save(path, np.concatenate([index[:, ::-1], np.array(cls)[:, None]], axis=1).astype(np.int64))
        tables["scene"].append({"token": scene_token, "name": name, "description": "", "log_token": "log0",
                                "nbr_samples": len(frames), "first_sample_token": samples[0],
                                "last_sample_token": samples[-1]})
    tables["category"] = [{"token": t, "name": n, "description": ""} for n, t in categories.items()]
    tables["instance"] = list(instances.values())
    (root / VERSION).mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (root / VERSION / f"{name}.json").write_text(json.dumps(rows))
    if splits is not None:
        (root / VERSION / "splits.json").write_text(json.dumps(splits))
    return root


def moving_car_scene(num_frames=8, ego_speed=1.0):
    """The ego drives along +x at ``ego_speed`` m per frame; a car drives beside it at 2 m per frame."""
    return [{"ego": (ego_speed * k, 0.0, 0.0),
             "boxes": [("car1", "vehicle.car", (5.0 + 2.0 * k, 3.0, 0.5), (1.9, 4.5, 1.6), 0.0, 4),
                       ("ped1", "human.pedestrian.adult", (2.0, -4.0, 0.8), (0.6, 0.7, 1.7), 1.0, 1 if k < 5 else 3)]}
            for k in range(num_frames)]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    write_tiny_nuscenes(root, {"scene-0001": moving_car_scene(), "scene-0002": moving_car_scene(5)},
                        occ_root=root / "occ", splits={"train": ["scene-0001"], "val": ["scene-0002"]})
    return root


def test_records_carry_poses_cameras_and_boxes(tiny):
    source = NuScenesSource(tiny, VERSION, occ_root=tiny / "occ")
    infos = {info.name: info for info in source.scenes()}
    assert {n: (i.split, i.num_frames) for n, i in infos.items()} == {
        "scene-0001": ("train", 8),
        "scene-0002": ("val", 5),
    }
    scene = source.scene(infos["scene-0001"].token)
    assert [f.index for f in scene.frames] == list(range(8)) and scene.split == "train"
    frame = scene.frames[3]
    np.testing.assert_allclose(frame.global_from_ego[:3, 3], [3.0, 0.0, 0.0])
    np.testing.assert_allclose(frame.ego_from_lidar[:3, 3], [0.9, 0.0, 1.8])
    assert [c.channel for c in frame.cameras] == list(CAMERA_CHANNELS)
    camera = frame.cameras[2]
    assert (camera.width, camera.height) == (64, 48) and (tiny / camera.path).is_file()
    np.testing.assert_allclose(camera.intrinsic, INTRINSIC)
    np.testing.assert_allclose(camera.global_from_ego[:3, 3], [3.0 + 0.1 * 3, 0.0, 0.0])  # its own ego pose
    boxes = {b.instance_token: b for b in frame.boxes}
    assert boxes["car1"].category == "vehicle.car" and boxes["car1"].visibility == 4
    np.testing.assert_allclose(boxes["car1"].translation, [11.0, 3.0, 0.5])
    assert boxes["ped1"].visibility == 1 and boxes["ped1"].num_lidar_pts == 5
    assert frame.occupancy_path.endswith(f"scene_tok-scene-0001/occupancy/{frame.lidar_token}.npy")


def test_bad_dataroot_version_and_tables_are_named(tmp_path, tiny):
    with pytest.raises(SourceError, match="no such folder"):
        NuScenesSource(tmp_path / "nope", VERSION)
    with pytest.raises(SourceError, match="no version folder 'v9'"):
        NuScenesSource(tiny, "v9")
    with pytest.raises(SourceError, match="occupancy root"):
        NuScenesSource(tiny, VERSION, occ_root=tmp_path / "no-occ")
    broken = write_tiny_nuscenes(tmp_path / "broken", {"scene-0001": moving_car_scene(2)})
    (broken / VERSION / "ego_pose.json").write_text("[{")
    with pytest.raises(SourceError, match="ego_pose.json: broken JSON"):
        NuScenesSource(broken, VERSION)
    (broken / VERSION / "ego_pose.json").unlink()
    with pytest.raises(SourceError, match="ego_pose.json: missing nuScenes table"):
        NuScenesSource(broken, VERSION)


def test_official_split_without_splits_file(tmp_path):
    root = write_tiny_nuscenes(tmp_path, {"scene-0001": moving_car_scene(2), "scene-0003": moving_car_scene(2),
                                          "odd-name": moving_car_scene(2)})
    source = NuScenesSource(root, VERSION)
    splits = {info.name: info.split for info in source.scenes()}
    assert splits == {"scene-0001": "train", "scene-0003": "val", "odd-name": None}


def test_nuscenes_is_a_source_opened_by_name_and_takes_no_options(tiny):
    from cam4docc.sources import Source, open_source

    source = open_source("nuscenes", tiny, VERSION, occ_root=tiny / "occ")
    assert isinstance(source, Source) and source.has_occupancy and source.resolved_options() == {}
    with pytest.raises(SourceError, match="takes no options"):
        open_source("nuscenes", tiny, VERSION, options={"visibility": "none"})
