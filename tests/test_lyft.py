"""Lyft adapter pieces that need no dataset: the split, the visibility substitute, options."""

import json

import numpy as np
import pytest

from cam4docc import geometry as geo
from cam4docc.builder.classes import gmo_class
from cam4docc.sources import lyft
from cam4docc.sources.records import CameraRecord
from cam4docc.synthetic.lyft import nuscenes_to_lyft_category


# --------------------------------------------------------------------------- split
def test_default_split_is_130_50_on_180_scenes_and_deterministic():
    names = [f"host-a{i:03d}-lidar0" for i in range(180)]
    split = lyft.split_scenes(names)
    assert sorted(split) == sorted(names)
    assert sum(s == "train" for s in split.values()) == 130
    assert sum(s == "val" for s in split.values()) == 50
    assert lyft.split_scenes(list(reversed(names))) == split  # input order does not matter
    other = lyft.split_scenes(names, seed=1)
    assert other != split and sum(s == "train" for s in other.values()) == 130


@pytest.mark.parametrize("count, train", [(0, 0), (1, 1), (4, 3), (9, 6)])
def test_default_split_keeps_the_proportion_on_subsets(count, train):
    split = lyft.split_scenes([f"s{i}" for i in range(count)])
    assert sum(s == "train" for s in split.values()) == train
    assert len(split) == count


def test_split_file_lists_scenes_explicitly(tmp_path):
    path = tmp_path / "split.json"
    path.write_text(json.dumps({"train": ["b", "c"], "val": ["a"]}))
    assert lyft.split_scenes(["a", "b", "c", "d"], path) == {"b": "train", "c": "train", "a": "val"}
    path.write_text(json.dumps({"train": ["b", "zz"]}))
    with pytest.raises(lyft.LyftSourceError, match="zz"):
        lyft.split_scenes(["a", "b"], path)
    path.write_text(json.dumps({"train": ["a"], "val": ["a"]}))
    with pytest.raises(lyft.LyftSourceError, match="both"):
        lyft.split_scenes(["a"], path)
    path.write_text("[1, 2]")
    with pytest.raises(lyft.LyftSourceError, match="mapping"):
        lyft.split_scenes(["a"], path)
    with pytest.raises(lyft.LyftSourceError, match="cannot read"):
        lyft.split_scenes(["a"], tmp_path / "missing.yaml")


# --------------------------------------------------------------------------- categories
def test_lyft_categories_map_to_gmo():
    expected = {
        "car": "car", "truck": "truck", "bus": "bus", "other_vehicle": "truck", "emergency_vehicle": "car",
        "motorcycle": "motorcycle", "bicycle": "bicycle", "pedestrian": "pedestrian", "animal": None,
    }
    assert set(expected) == set(lyft.CATEGORIES)
    assert {name: gmo_class(name) for name in lyft.CATEGORIES} == expected
    assert gmo_class("emergency_vehicle", include_emergency=False) is None
    assert gmo_class("unknown_thing") is None


def test_nuscenes_categories_convert_to_lyft_names():
    assert nuscenes_to_lyft_category("vehicle.bus.bendy") == "bus"
    assert nuscenes_to_lyft_category("vehicle.trailer") == "other_vehicle"
    assert nuscenes_to_lyft_category("vehicle.construction") == "other_vehicle"
    assert nuscenes_to_lyft_category("vehicle.emergency.police") == "emergency_vehicle"
    assert nuscenes_to_lyft_category("human.pedestrian.child") == "pedestrian"
    assert nuscenes_to_lyft_category("animal") == "animal"
    assert nuscenes_to_lyft_category("movable_object.barrier") is None
    assert nuscenes_to_lyft_category("static_object.bicycle_rack") is None
    # every converted name is one of Lyft's, and GMO-ness survives the conversion
    for name in ("vehicle.car", "vehicle.truck", "vehicle.motorcycle", "vehicle.bicycle", "human.pedestrian.adult"):
        converted = nuscenes_to_lyft_category(name)
        assert converted in lyft.CATEGORIES and gmo_class(converted) is not None


# --------------------------------------------------------------------------- visibility
def _camera(yaw: float, width=64, height=48) -> CameraRecord:
    """A camera at the origin looking along global heading ``yaw`` (camera z forward, x right, y down)."""
    camera_axes = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # ego <- camera
    ego_from_camera = geo.make_transform(geo.yaw_to_matrix(yaw) @ camera_axes, [0, 0, 1.5])
    intrinsic = np.array([[32.0, 0, width / 2], [0, 32.0, height / 2], [0, 0, 1]])
    return CameraRecord("c", "CAM_FRONT", "x.jpeg", width, height, 0, intrinsic, ego_from_camera, np.eye(4))


def _box(x, y, yaw=0.0, size=(2.0, 4.0, 1.5)):
    return {"translation": [x, y, 1.0], "size": list(size), "rotation": geo.yaw_to_quaternion(yaw).tolist()}


def _slow_fraction(box, cameras, per_axis):
    """One point at a time, the obvious way."""
    points = geo.box_sample_points(box["translation"], box["size"], geo.quaternion_to_matrix(box["rotation"]), per_axis)
    seen = 0
    for point in points:
        for camera in cameras:
            camera_from_global = np.linalg.inv(camera.global_from_ego @ camera.ego_from_camera)
            p = camera_from_global @ np.append(point, 1.0)
            if p[2] < 0.1:
                continue
            u, v = (camera.intrinsic @ p[:3])[:2] / p[2]
            if 0 <= u < camera.width and 0 <= v < camera.height:
                seen += 1
                break
    return seen / len(points)


def test_image_fraction_matches_slow_reference():
    rng = np.random.default_rng(0)
    cameras = [_camera(0.0), _camera(np.pi)]
    boxes = [_box(*rng.uniform(-30, 30, 2), yaw=rng.uniform(-3, 3)) for _ in range(25)]
    boxes += [_box(12.0, 0.0), _box(-12.0, 0.0), _box(0.0, 15.0), _box(0.5, 0.0)]  # in front, behind, aside, on top
    fast = lyft.image_fraction(boxes, cameras, points_per_axis=3)
    slow = [_slow_fraction(b, cameras, 3) for b in boxes]
    np.testing.assert_allclose(fast, slow)
    assert fast[-4] == 1.0 and fast[-3] == 1.0 and fast[-2] == 0.0
    assert 0.0 < fast.mean() < 1.0


def test_image_fraction_edge_cases():
    assert lyft.image_fraction([], [_camera(0.0)]).shape == (0,)
    assert lyft.image_fraction([_box(10.0, 0.0)], []).tolist() == [0.0]  # no camera sees nothing
    assert lyft.image_fraction([_box(10.0, 0.0)], [_camera(0.0)]).tolist() == [1.0]


def test_fraction_to_visibility_level_uses_nuscenes_bins():
    levels = lyft.fraction_to_visibility_level(np.array([0.0, 0.39, 0.4, 0.59, 0.6, 0.79, 0.8, 1.0]))
    assert levels.tolist() == [1, 1, 2, 2, 3, 3, 4, 4]


def test_options_are_checked():
    with pytest.raises(lyft.LyftSourceError, match="visibility"):
        lyft.LyftOptions(visibility="camera")
    with pytest.raises(lyft.LyftSourceError):
        lyft.LyftOptions(frame_interval=0.0)


def test_missing_dataset_folders_name_the_path(tmp_path):
    with pytest.raises(lyft.LyftSourceError, match="not a folder"):
        lyft.LyftSource(tmp_path / "nothing")
    with pytest.raises(lyft.LyftSourceError, match="scene.json"):
        lyft.LyftSource(tmp_path, "v1.01-train")
    (tmp_path / "v1.01-train").mkdir()
    (tmp_path / "v1.01-train" / "scene.json").write_text("[]")
    with pytest.raises(lyft.LyftSourceError, match="category.json"):
        lyft.LyftSource(tmp_path)  # the default version is the official release's folder
    (tmp_path / "tables").mkdir()
    (tmp_path / "tables" / "scene.json").write_text("[")
    with pytest.raises(lyft.LyftSourceError, match="tables"):
        lyft.LyftSource(tmp_path, options=lyft.LyftOptions(json_dir="tables"))


def test_both_devkits_import_together_under_numpy_1():
    from lyft_dataset_sdk.lyftdataset import LyftDataset
    from nuscenes.nuscenes import NuScenes

    assert int(np.__version__.split(".")[0]) < 2  # nuscenes-devkit's pin, kept by pyproject.toml
    assert callable(LyftDataset) and callable(NuScenes)
