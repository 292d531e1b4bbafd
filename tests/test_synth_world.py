"""The synthetic world model: options, motion, placement, the constant-velocity world."""

from __future__ import annotations

import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes

from cam4docc import geometry as geo
from cam4docc.synthetic import WorldOptions, custom_world, generate
from cam4docc.synthetic import catalog as cat
from cam4docc.synthetic.layout import build_world
from cam4docc.synthetic.render import render_camera
from cam4docc.synthetic.sensors import CAMERAS, ego_from_lidar


@pytest.fixture(scope="module")
def world():
    options = WorldOptions(frames_per_scene=12, image_size=(90, 160), num_lane_agents=14, num_parked=10,
                           num_pedestrians=12, num_cross_agents=3, static_density=0.7)
    return build_world(0, 0, options, "scene-0001")


def test_options_are_checked():
    with pytest.raises(ValueError, match="frames_per_scene"):
        WorldOptions(frames_per_scene=0).check()
    with pytest.raises(ValueError, match="gap_fraction"):
        WorldOptions(gap_fraction=-0.1).check()
    with pytest.raises(ValueError, match="unknown synthetic world option"):
        generate("/nonexistent/never-written", num_scenes=1, warp_speed=3)
    with pytest.raises(ValueError, match="preset"):
        generate("/nonexistent/never-written", preset="huge")


def test_agents_move_realistically_and_never_overlap(world):
    times = np.arange(0, world.options.duration + 1e-9, 0.25)
    kinds = {agent.kind for agent in world.agents}
    assert set(cat.GMO_KINDS) <= kinds
    stopped = turning = parked = 0
    for agent in world.agents:
        xy, yaw = agent.trajectory.at(np.arange(-1, world.options.duration + 1, 0.05))
        speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.05
        assert speed.max() <= cat.KINDS[agent.kind].speed[1] * 1.3 + 1e-6, agent.kind  # kerbside lanes on curves
        stopped += speed.max() > 1 and speed.min() < 0.05
        parked += speed.max() == 0
        turning += np.ptp(yaw) > np.deg2rad(20)
    assert stopped >= 1 and parked >= 3 and turning >= 1
    ego_speed = [np.linalg.norm(world.ego.velocity(t)) for t in times]
    assert 4.0 <= min(ego_speed) and max(ego_speed) <= 12.5
    for t in times:
        boxes = world.boxes_at(t)
        footprint = (boxes.centres[:, :2], boxes.sizes[:, :2], boxes.yaws)
        agents = slice(world.num_static, None)
        overlap = geo.boxes_overlap_bev(
            footprint[0][agents, None],
            footprint[1][agents, None],
            footprint[2][agents, None],
            footprint[0][None],
            footprint[1][None],
            footprint[2][None],
        )
        own = np.arange(len(world.agents))
        overlap[own, world.num_static + own] = False
        towed = [i for i, a in enumerate(world.agents) if a.motion == "towed"]  # a trailer may touch its truck
        for i in towed:
            overlap[i, world.num_static + i - 1] = overlap[i - 1, world.num_static + i] = False
        assert not overlap.any(), f"agents overlap at t = {t}"


def test_road_raster_matches_exact_coordinates(world):
    rng = np.random.default_rng(0)
    s = rng.uniform(world.road.path[0, 0] + 200, world.road.path[-1, 0] - 200, 500)
    xy, _ = world.road.pose_at(s, rng.uniform(-12, 12, 500))
    x0, y0, x1, y1 = world.road.focus
    xy = xy[(xy[:, 0] > x0) & (xy[:, 0] < x1) & (xy[:, 1] > y0) & (xy[:, 1] < y1)]
    fast_s, fast_lateral = world.road.road_coordinates(xy)
    exact_s, exact_lateral = world.road._exact_coordinates(xy)
    assert len(xy) > 50
    np.testing.assert_allclose(fast_lateral, exact_lateral, atol=0.02)
    np.testing.assert_allclose(fast_s, exact_s, atol=0.05)


def test_camera_depth_matches_a_box_in_front():
    options = WorldOptions(frames_per_scene=1, image_size=(90, 160))
    scene = custom_world("scene-box", 0, options, agents=[("truck", (12.0, 0.0), 0.0, (2.5, 6.0, 3.0), 0.0)])
    camera = CAMERAS[0]
    result = render_camera(scene.boxes_at(0.0), scene.road, scene.ego_transform(0.0) @ camera.ego_from_camera(),
                           camera.intrinsic((90, 160)), (90, 160))
    centre = result.box_index[45, 80], result.depth[45, 80]
    assert centre[0] == scene.num_static and centre[1] == pytest.approx(12.0 - 3.0 - camera.translation[0], abs=1e-6)
    sky = np.isinf(result.depth)
    assert sky[0].all() and not sky[-1].any()  # sky at the top, ground at the bottom
    assert result.own_pixels[scene.num_static] == np.count_nonzero(result.box_index == scene.num_static)


def test_constant_velocity_world(constant_velocity_world):
    info = constant_velocity_world
    nusc = NuScenes(version=info.version, dataroot=str(info.dataroot), verbose=False)
    samples = sorted(nusc.sample, key=lambda s: s["timestamp"])
    assert len(samples) == 8 and np.all(np.diff([s["timestamp"] for s in samples]) == 500_000)
    ego = [nusc.get("ego_pose", nusc.get("sample_data", s["data"]["LIDAR_TOP"])["ego_pose_token"]) for s in samples]
    ego_xy = np.array([e["translation"][:2] for e in ego])
    np.testing.assert_allclose(np.diff(ego_xy, 2, axis=0), 0, atol=1e-6)
    assert 4 <= np.linalg.norm(ego_xy[1] - ego_xy[0]) / 0.5 <= 12.5
    sample_time = {s["token"]: s["timestamp"] / 1e6 for s in samples}
    moving = 0
    for instance in nusc.instance:
        annotations, token = [], instance["first_annotation_token"]
        while token:
            annotations.append(nusc.get("sample_annotation", token))
            token = annotations[-1]["next"]
        t = np.array([sample_time[a["sample_token"]] for a in annotations])
        xyz = np.array([a["translation"] for a in annotations])
        if len(annotations) >= 3:
            velocity = np.diff(xyz, axis=0) / np.diff(t)[:, None]
            np.testing.assert_allclose(velocity, velocity[0][None].repeat(len(velocity), 0), atol=1e-6)
            moving += np.linalg.norm(velocity[0]) > 0.5
        assert len({tuple(np.round(a["rotation"], 9)) for a in annotations}) == 1
        category = nusc.get("category", instance["category_token"])["name"]
        if category.startswith(("vehicle.", "human.")):
            assert len(annotations) >= 7  # present in (nearly) every key frame: it stays in range
            for a in annotations:
                sample = nusc.get("sample", a["sample_token"])
                lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
                ego_pose = nusc.get("ego_pose", lidar["ego_pose_token"])
                local = geo.transform_points(geo.invert_transform(geo.pose_record_to_transform(ego_pose)),
                                             np.array([a["translation"]]))[0]
                assert np.abs(local[:2]).max() < 45
    assert moving >= 5
    assert geo.transform_points(ego_from_lidar(), np.zeros((1, 3)))[0][0] == pytest.approx(0.9437, abs=1e-3)


def test_full_preset_has_nuscenes_like_density():
    from cam4docc.synthetic.generate import PRESETS

    _, version, options = PRESETS["full"]
    assert version == "v1.0-trainval" and options.image_size == (900, 1600)
    scene = build_world(0, 0, options, "scene-0001")
    annotated = [i for i, kind in enumerate(scene.static_kinds) if cat.KINDS[kind].category]
    for t in np.arange(0, options.duration + 1e-9, 5.0):
        boxes = scene.boxes_at(t)
        lidar_xy = (scene.ego_transform(t) @ ego_from_lidar())[:2, 3]
        near = np.linalg.norm(boxes.centres[:, :2] - lidar_xy, axis=1) <= options.annotation_radius
        count = near[scene.num_static:].sum() + near[annotated].sum()
        assert count >= 40, f"only {count} annotated objects at t = {t}"
