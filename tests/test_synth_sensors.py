"""The rendered sensors agree with the world and the annotations: boxes projected into the
cameras land on their object's colour, LiDAR points lie on surfaces (and inside the boxes they
hit), occupancy agrees with the GMO boxes, and occlusion lowers the visibility token."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.geometry_utils import BoxVisibility, view_points
from PIL import Image

from cam4docc import geometry as geo
from cam4docc.synthetic import WorldOptions, custom_world, write_worlds
from cam4docc.synthetic import catalog as cat
from cam4docc.synthetic.nuscenes_format import occupancy_path
from cam4docc.synthetic.sensors import CAMERA_CHANNELS

GMO_CATEGORIES = {cat.KINDS[k].category: cat.KINDS[k] for k in cat.KINDS
                  if cat.KINDS[k].occupancy_class in cat.MOVABLE_CLASSES}
CATEGORY_CLASS = {kind.category: kind.occupancy_class for kind in cat.KINDS.values() if kind.category}


@pytest.fixture(scope="module")
def nusc(mini_world):
    return NuScenes(version=mini_world.version, dataroot=str(mini_world.dataroot), verbose=False)


@pytest.fixture(scope="module")
def worlds(mini_world):
    return {world.name: world for world in mini_world.worlds()}


def _chromaticity(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb, dtype=np.float64)
    return rgb[..., :2] / np.maximum(rgb.sum(-1, keepdims=True), 1e-9)


def _world_at(nusc, worlds, sample):
    world = worlds[nusc.get("scene", sample["scene_token"])["name"]]
    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    global_from_lidar = geo.global_from_sensor(nusc.get("ego_pose", lidar["ego_pose_token"]),
                                               nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"]))
    return world, world.boxes_at((sample["timestamp"] - world.start_timestamp) / 1e6), lidar, global_from_lidar


def test_projected_boxes_land_on_their_object_colour(nusc):
    palette = [(name, kind.colour) for name, kind in cat.KINDS.items()]
    palette += [(f"ground{c}", colour) for c, colour in cat.GROUND_COLOURS.items()] + [("sky", cat.SKY_COLOUR)]
    chroma = _chromaticity(np.array([colour for _, colour in palette]))
    tested, passed = 0, 0
    for sample in nusc.sample:
        for channel in CAMERA_CHANNELS:
            path, boxes, intrinsic = nusc.get_sample_data(sample["data"][channel], box_vis_level=BoxVisibility.ALL)
            image = np.asarray(Image.open(path), dtype=np.float64)
            for box in boxes:
                annotation = nusc.get("sample_annotation", box.token)
                if box.name not in GMO_CATEGORIES or annotation["visibility_token"] != "4":
                    continue
                corners = view_points(box.corners(), intrinsic, normalize=True)[:2]
                if np.ptp(corners, axis=1).min() < 8:
                    continue  # too small to sample a clean patch
                u, v = view_points(box.center[:, None], intrinsic, normalize=True)[:2, 0].astype(int)
                patch = image[v - 1:v + 2, u - 1:u + 2].reshape(-1, 3).mean(0)
                nearest = palette[int(np.argmin(np.linalg.norm(chroma - _chromaticity(patch), axis=1)))][0]
                tested += 1
                passed += (
                    cat.KINDS.get(nearest) is not None and cat.KINDS[nearest].colour == GMO_CATEGORIES[box.name].colour
                )
    assert tested >= 5
    assert passed >= 0.9 * tested, f"{passed} of {tested} projected box centres show their object's colour"


def test_lidar_points_lie_on_surfaces_and_inside_the_boxes_they_hit(nusc, worlds):
    for sample in nusc.sample[::3]:
        world, boxes, lidar, global_from_lidar = _world_at(nusc, worlds, sample)
        raw = np.fromfile(Path(nusc.dataroot) / lidar["filename"], dtype=np.float32).reshape(-1, 5)
        points = geo.transform_points(global_from_lidar, raw[:, :3].astype(np.float64))
        on_ground = np.abs(points[:, 2]) < 0.04
        near = np.linalg.norm(boxes.centres[:, :2] - global_from_lidar[:2, 3], axis=1) < 90 + boxes.radii
        on_surface = np.zeros(len(points), dtype=bool)
        for i in np.nonzero(near)[0]:
            local = (points - boxes.centres[i]) @ boxes.rotation(i)
            w, l, h = boxes.sizes[i]
            outside = np.max(np.abs(local) - np.array([l, w, h]) / 2, axis=1)  # box-frame Chebyshev distance
            on_surface |= np.abs(outside) < 0.04
        assert np.all(on_ground | on_surface), f"{np.count_nonzero(~(on_ground | on_surface))} points float in space"
        assert on_ground.mean() > 0.2 and on_surface.mean() > 0.05
        annotations = [nusc.get("sample_annotation", token) for token in sample["anns"]]
        matched = 0
        for annotation in annotations:
            box = nusc.get_box(annotation["token"])
            inside = geo.points_in_box(points, box.center, box.wlh, box.rotation_matrix, margin=0.05)
            # Points at the very base of a box are indistinguishable from ground points beside it.
            lower, upper = np.count_nonzero(inside & ~on_ground), np.count_nonzero(inside)
            matched += int(lower <= annotation["num_lidar_pts"] <= upper)
        assert matched >= 0.95 * len(annotations)
        assert sum(a["num_lidar_pts"] > 0 for a in annotations) >= 5


def test_occupancy_agrees_with_the_gmo_boxes(nusc, worlds, mini_world):
    grid = geo.VoxelGrid()
    for sample in nusc.sample[::2]:
        world, boxes, lidar, global_from_lidar = _world_at(nusc, worlds, sample)
        rows = np.load(mini_world.dataroot / occupancy_path(sample["scene_token"], lidar["token"]))
        assert rows.ndim == 2 and rows.shape[1] == 4 and np.issubdtype(rows.dtype, np.integer)
        index = rows[:, [2, 1, 0]]
        assert grid.in_range(index).all() and set(np.unique(rows[:, 3])) <= set(range(17))
        assert len(np.unique(grid.flatten(index))) == len(rows)
        assert np.any(rows[:, 3] == cat.NOISE) and np.any(rows[:, 3] == cat.MANMADE)
        ground = np.isin(rows[:, 3], [cat.DRIVEABLE, cat.SIDEWALK, cat.TERRAIN])
        assert len(np.unique(rows[ground, 0])) == 1  # one ground layer
        movable = np.isin(rows[:, 3], cat.MOVABLE_CLASSES)
        rows = rows[movable]
        centres = geo.transform_points(global_from_lidar, grid.index_to_centre(index[movable]))
        explained = np.zeros(len(rows), dtype=bool)
        for i in range(world.num_static, len(boxes)):  # every movable voxel is inside an agent of its class
            inside = geo.points_in_box(centres, boxes.centres[i], boxes.sizes[i], boxes.rotation(i), margin=1e-6)
            explained |= inside & (rows[:, 3] == boxes.classes[i])
        assert len(rows) > 100 and np.all(explained)
        checked = 0
        for token in sample["anns"]:  # every GMO box well inside the grid has its voxels
            box = nusc.get_box(token)
            if box.name not in GMO_CATEGORIES:
                continue
            centre_lidar = geo.transform_points(geo.invert_transform(global_from_lidar), box.center[None])[0]
            if np.abs(centre_lidar[:2]).max() > 45:
                continue
            inside = geo.points_in_box(centres, box.center, box.wlh, box.rotation_matrix, margin=1e-6)
            own = inside & (rows[:, 3] == CATEGORY_CLASS[box.name])
            expected = np.prod(box.wlh) / grid.voxel_size ** 3
            assert 0.5 * expected <= own.sum() <= 1.5 * expected + 10, box.name
            checked += 1
        assert checked >= 3


def test_an_object_behind_a_building_gets_a_lower_visibility(tmp_path):
    options = WorldOptions(frames_per_scene=1, image_size=(90, 160), lidar_azimuth_steps=128)
    car = ("car", (20.0, 0.0), 0.0, (1.95, 4.6, 1.7), 0.0)
    building = ("building", (10.0, 0.0), (8.0, 3.0, 5.0), 0.0)
    worlds = [
        custom_world("scene-open", 0, options, agents=[car]),
        custom_world("scene-hidden", 1, options, agents=[car], statics=[building]),
        custom_world(
            "scene-half", 2, options, agents=[car], statics=[("building", (10.0, -1.75), (3.0, 3.0, 5.0), 0.0)]
        ),
    ]
    write_worlds(tmp_path, worlds)
    nusc = NuScenes(version="v1.0-mini", dataroot=str(tmp_path), verbose=False)
    tokens = {}
    for scene in nusc.scene:
        sample = nusc.get("sample", scene["first_sample_token"])
        cars = [nusc.get("sample_annotation", t) for t in sample["anns"]]
        assert len(cars) == 1
        tokens[scene["name"]] = cars[0]["visibility_token"]
        assert cars[0]["num_lidar_pts"] > 0 or scene["name"] == "scene-hidden"
    assert tokens["scene-open"] == "4" and tokens["scene-hidden"] == "1"
    assert tokens["scene-hidden"] < tokens["scene-half"] < tokens["scene-open"]
