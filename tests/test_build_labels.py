"""Label logic of the builder on hand-made records: boxes, gaps, validity, ids, flow, fine labels."""


import numpy as np

from cam4docc import geometry, io
from cam4docc.builder.assemble import SceneContext, build_sequence
from cam4docc.builder.config import BuildConfig
from cam4docc.builder.sequences import Window, scene_windows
from cam4docc.builder.tracks import DROP_FUTURE, DROP_RANGE, DROP_VISIBILITY, scene_tracks, window_instances
from cam4docc.builder.voxelise import assign_fine_instances, pool_voxels, voxelise_boxes
from cam4docc.config import GridConfig, SequenceConfig
from cam4docc.io.fine import frame_path, write_frame
from cam4docc.sources.records import BoxRecord, KeyFrameRecord, SceneRecord
from cam4docc.tasks import TASKS

SMALL = GridConfig(lower=(-4.0, -4.0, -1.0), upper=(4.0, 4.0, 1.0), voxel_size=0.2)  # 40 x 40 x 10
GRID = geometry.VoxelGrid.from_config(SMALL)


def box(token, centre, size=(0.8, 1.2, 0.8), yaw=0.0, visibility=4, category="vehicle.car"):
    return BoxRecord(f"ann-{token}-{centre}", token, category, visibility, np.asarray(centre, float),
                     np.asarray(size, float), geometry.yaw_to_quaternion(yaw), 10)


def scene(boxes_per_frame, ego=None, timestamps=None, occupancy=None):
    """A scene whose frame k has boxes ``boxes_per_frame[k]``, ego pose ``ego[k]`` (4 x 4)."""
    frames = []
    for k, boxes in enumerate(boxes_per_frame):
        frames.append(
            KeyFrameRecord(
                sample_token=f"s{k}",
                index=k,
                timestamp=(timestamps or [500_000 * i for i in range(len(boxes_per_frame))])[k],
                lidar_token=f"l{k}",
                lidar_path=f"samples/LIDAR_TOP/{k}.bin",
                global_from_ego=np.eye(4) if ego is None else ego[k],
                ego_from_lidar=np.eye(4),
                cameras=(),
                boxes=tuple(boxes),
                occupancy_path=None if occupancy is None else occupancy[k],
            )
        )
    return SceneRecord("scene-token", "scene-0001", "train", tuple(frames))


def config(**kw):
    return BuildConfig(grid=SMALL, sequence=SequenceConfig(2, 4), occupancy_grid=SMALL, **kw)


def build(scene_record, present, cfg=None, with_fine=False):
    cfg = cfg or config()
    context = SceneContext(scene_record, cfg, "/nonexistent", with_fine)
    return build_sequence(context, Window(scene_record.name, present - 2, 2, 4))


def write_and_read(tmp_path, built, cfg=None):
    cfg = cfg or config()
    io.write_index(tmp_path, io.DatasetIndex(grid=GRID, num_past=2, num_future=4, source="test", version="v",
                                             dataroot=".", has_fine=built.fine is not None, frame_interval=0.5))
    for name, frame in built.frames.items():
        write_frame(frame_path(tmp_path, built.meta.split, name), frame)
    io.write_sequence(tmp_path, built.meta, built.gmo, built.centres, built.fine)
    return built.meta.sequence_id


def test_windows_cover_every_run_of_seven_frames():
    windows = scene_windows("scene-0001", 10, 2, 4)
    assert [w.present for w in windows] == [2, 3, 4, 5]
    assert windows[0].sequence_id == "scene-0001_0002" and list(windows[-1].frame_indices) == list(range(3, 10))
    assert scene_windows("short", 6, 2, 4) == []


def test_constant_speed_box_exact_voxels_and_flow(tmp_path):
    # 0.4 m per key frame along x; box x in [-0.6, 0.6] + 0.4 t, y, z in [-0.4, 0.4]: voxel centres
    # (odd multiples of 0.1) inside: 6 in x, 4 in y, 4 in z = 96 per frame, none on a face.
    frames = [[box("car", (0.4 * (k - 2), 0.0, 0.0))] for k in range(7)]
    built = build(scene(frames), present=2)
    seq = write_and_read(tmp_path, built)
    for t in range(5):
        index, values = built.gmo.frame(t)
        assert len(index) == 96 and set(values["instance"]) == {1}
        x = GRID.flat_to_centre(index)[:, 0]
        np.testing.assert_allclose(np.unique(np.round(x, 6)), np.round(0.4 * t + np.arange(-0.5, 0.6, 0.2), 6))
    flows = io.read_flow(tmp_path, seq)
    for t, (index, flow) in enumerate(flows):
        centre = GRID.index_to_centre(index)
        expected = np.array([0.4 * (t - 1), 0.0, 0.0]) - centre  # to the box centre one step back
        np.testing.assert_allclose(flow, expected, atol=1e-5)
    # one voxel by hand: t = 0, centre (0.5, 0.3, 0.3) -> centre at t = -1 is (-0.4, 0, 0)
    index, flow = flows[0]
    row = np.flatnonzero(np.all(np.isclose(GRID.index_to_centre(index), [0.5, 0.3, 0.3]), axis=1))
    np.testing.assert_allclose(flow[row[0]], [-0.9, -0.3, -0.3], atol=1e-5)
    assert built.meta.instances[0].first_t == -2 and built.meta.instances[0].last_t == 4


def test_boxes_are_moved_into_the_present_lidar_frame():
    # Ego at (10, 5) with yaw 90 deg at every frame: a global box at (10, 7) is 2 m ahead (+x).
    ego = [geometry.make_transform(geometry.yaw_to_matrix(np.pi / 2), [10.0, 5.0, 0.0])] * 7
    built = build(scene([[box("car", (10.0, 7.0, 0.0), yaw=np.pi / 2)]] * 7, ego=ego), present=2)
    np.testing.assert_allclose(built.centres[2, 1], [2.0, 0.0, 0.0], atol=1e-6)
    assert len(built.gmo.frame(0)[0]) == 96  # yaw 90 in both: axis-aligned again in the present frame
    np.testing.assert_allclose(np.asarray(built.meta.frames[3].present_from_lidar), np.eye(4), atol=1e-12)


def test_annotation_gap_filled_at_constant_velocity_and_shorter_arc():
    timestamps = [0, 500_000, 1_000_000, 1_400_000, 2_000_000, 2_500_000, 3_000_000]
    yaw0, yaw4 = np.deg2rad(170.0), np.deg2rad(-170.0)
    frames = [[] for _ in range(7)]
    frames[1] = [box("car", (0.0, 0.0, 0.0), yaw=yaw0)]
    frames[4] = [box("car", (2.0, 1.0, 0.0), yaw=yaw4)]
    tracks = scene_tracks(scene(frames, timestamps=timestamps))
    (track,) = tracks
    assert sorted(track.boxes) == [1, 2, 3, 4]  # no extrapolation before the first or after the last
    gap = track.boxes[3]
    fraction = (1_400_000 - 500_000) / (2_000_000 - 500_000)
    np.testing.assert_allclose(gap.centre, [2.0 * fraction, 1.0 * fraction, 0.0])
    np.testing.assert_allclose(
        geometry.matrix_to_yaw(gap.rotation), geometry.wrap_angle(yaw0 + fraction * np.deg2rad(20))
    )
    assert gap.interpolated and gap.visibility is None and not track.boxes[4].interpolated


def _valid_tokens(frames, present=2, **kw):
    cfg = config(**kw)
    s = scene(frames)
    lidar_from_global = geometry.invert_transform(s.frames[present].global_from_lidar)
    instances, dropped = window_instances(scene_tracks(s), Window(s.name, present - 2, 2, 4), lidar_from_global, cfg)
    return {i.track.instance_token: i for i in instances}, dropped


def test_low_visibility_newcomer_dropped_but_later_well_seen_kept():
    frames = [[box("dim", (0, 0, 0), visibility=1), box("later", (1, 1, 0), visibility=1 if k == 0 else 3),
               box("future_dim", (2, 2, 0), visibility=1 if k < 3 else 4)] for k in range(7)]
    valid, dropped = _valid_tokens(frames)
    assert set(valid) == {"later"}
    assert dropped[DROP_VISIBILITY] == 2  # future_dim is seen well only at t > 0
    valid, _ = _valid_tokens(frames, min_visibility=1)
    assert set(valid) == {"dim", "later", "future_dim"}


def test_first_seen_in_the_future_dropped():
    frames = [[box("early", (0, 0, 0))]] + [[box("early", (0, 0, 0))] for _ in range(2)] + [
        [box("early", (0, 0, 0)), box("late", (1, 0, 0))] for _ in range(4)]
    valid, dropped = _valid_tokens(frames)
    assert set(valid) == {"early"} and dropped[DROP_FUTURE] == 1


def test_box_leaving_the_range_per_instance_or_per_frame():
    # x = 2.0 + 0.5 t: inside x < 4 up to t = 3, outside at t = 4 (x = 4.0 is outside [-4, 4)).
    frames = [[box("leaver", (2.0 + 0.5 * (k - 2), 0, 0)), box("stay", (-2, -2, 0))] for k in range(7)]
    valid, dropped = _valid_tokens(frames)
    assert set(valid) == {"stay"} and dropped[DROP_RANGE] == 1
    valid, dropped = _valid_tokens(frames, range_rule="frame")
    assert set(valid) == {"leaver", "stay"} and valid["leaver"].labelled == (0, 1, 2, 3) and not dropped
    built = build(scene(frames), present=2, cfg=config(range_rule="frame"))
    leaver = next(i.id for i in built.meta.instances if i.instance_token == "leaver")
    assert leaver not in built.gmo.frame(4)[1]["instance"] and leaver in built.gmo.frame(3)[1]["instance"]
    assert np.all(np.isfinite(built.centres[6, leaver]))  # its centre still exists for the flow


def test_instance_ids_stable_over_the_sequence():
    frames = [[box("b", (-2, 0, 0), category="vehicle.bus.rigid"), box("a", (2, 0, 0)),
               box("p", (0, 2, 0), size=(0.6, 0.6, 0.8), category="human.pedestrian.adult"),
               box("cone", (0, -2, 0), category="movable_object.trafficcone")] for _ in range(3)]
    frames += [[box("a", (2, 0, 0)), box("b", (-2, 0, 0), category="vehicle.bus.rigid"),
                box("p", (0, 2, 0), size=(0.6, 0.6, 0.8), category="human.pedestrian.adult")] for _ in range(4)]
    built = build(scene(frames), present=2)
    ids = {i.instance_token: i.id for i in built.meta.instances}
    assert ids == {"a": 1, "b": 2, "p": 3}  # sorted by (first_t, token); the cone is no GMO
    assert {i.instance_token: i.gmo_class for i in built.meta.instances} == {"a": "car", "b": "bus", "p": "pedestrian"}
    for t in range(5):
        index, values = built.gmo.frame(t)
        centres = GRID.flat_to_centre(index)
        assert np.all(centres[values["instance"] == ids["a"], 0] > 0)
        assert np.all(centres[values["instance"] == ids["b"], 0] < 0)
        assert np.all(centres[values["instance"] == ids["p"], 1] > 1)


def test_empty_scene_gives_empty_labels(tmp_path):
    built = build(scene([[] for _ in range(7)]), present=2)
    assert built.gmo.num_frames == 5 and len(built.gmo.index) == 0 and built.centres.shape == (7, 1, 3)
    seq = write_and_read(tmp_path, built)
    assert io.read_labels(tmp_path, seq, 1).sum() == 0 and all(len(f) == 0 for _, f in io.read_flow(tmp_path, seq))


def test_voxelise_boxes_matches_dense_reference():
    rng = np.random.default_rng(0)
    boxes = [
        (
            i + 1,
            rng.uniform(-3, 3, 3) * [1, 1, 0.2],
            rng.uniform(0.3, 2.5, 3),
            geometry.yaw_to_matrix(rng.uniform(-3, 3)),
        )
        for i in range(6)
    ]
    flat, ids = voxelise_boxes(GRID, boxes)
    centres = GRID.flat_to_centre(np.arange(GRID.num_voxels))
    expected = np.zeros(GRID.num_voxels, np.int64)
    best = np.full(GRID.num_voxels, np.inf)
    for ident, centre, size, rotation in boxes:
        inside = geometry.points_in_box(centres, centre, size, rotation)
        distance = np.linalg.norm(centres - centre, axis=1)
        take = inside & (distance < best)
        expected[take], best[take] = ident, distance[take]
    np.testing.assert_array_equal(flat, np.flatnonzero(expected))
    np.testing.assert_array_equal(ids, expected[flat])
    hull, _ = voxelise_boxes(GRID, boxes, "hull")
    assert set(flat) <= set(hull)


def test_a_voxel_listed_twice_takes_the_majority_then_the_movable_class():
    # three rows of one voxel: car, car, road -> car (majority); two of another: road, car -> car (tie)
    flat = GRID.flatten(np.array([[5, 5, 5], [5, 5, 5], [5, 5, 5], [9, 9, 5], [9, 9, 5], [30, 30, 5]]))
    pooled, cls = pool_voxels(flat, np.array([4, 4, 11, 11, 4, 16], np.uint8))
    np.testing.assert_array_equal(GRID.unflatten(pooled), [[5, 5, 5], [9, 9, 5], [30, 30, 5]])
    np.testing.assert_array_equal(cls, [4, 4, 16])


def _write_occupancy(path, indices_xyz, cls):
    zyx = np.asarray(indices_xyz)[:, ::-1]
    np.save(path, np.concatenate([zyx, np.asarray(cls)[:, None]], axis=1).astype(np.int64))
    return str(path)


def test_four_task_merges_on_built_fine_labels(tmp_path):
    # A car box at the origin in every frame (voxels x 17..22, y 18..21, z 3..6); per frame one
    # occupancy file in that frame's LiDAR frame with: car voxels inside the box, a car voxel far from
    # any valid box, a road voxel under the box, a noise voxel.
    ego = [geometry.make_transform(np.eye(3), [0.2 * k, 0.0, 0.0]) for k in range(7)]  # ego moves one voxel a frame
    occupancy = []
    for k in range(7):
        shift = k - 2  # present-frame index = LiDAR-frame index + shift
        inside = [[19 - shift, 19, 4], [20 - shift, 20, 5]]
        occupancy.append(_write_occupancy(tmp_path / f"occ{k}.npy", inside + [[35 - shift, 35, 4], [19 - shift, 19, 0],
                                          [5 - shift, 30, 2]], [4, 4, 4, 11, 0]))
    frames = [[box("car", (0.0, 0.0, 0.0) + ego[k][:3, 3] * 0)] for k in range(7)]  # box fixed in global frame
    built = build(scene(frames, ego=ego, occupancy=occupancy), present=2, with_fine=True)
    out = tmp_path / "root"
    seq = write_and_read(out, built)
    labels = {task: io.read_labels(out, seq, task) for task in TASKS}
    for t in range(5):
        # the present frame at key frame 2 is at x = 0.4; the global box centre sits at -0.4 in it
        car = GRID.point_to_index(np.array([[-0.4, 0.0, 0.0]]))[0]
        def at(task, ijk):
            return labels[task][t][tuple(ijk)]
        for task in (2, 4):
            assert at(task, [19, 19, 4]) == io.GMO and at(task, [20, 20, 5]) == io.GMO
            assert at(task, [35, 35, 4]) == io.IGNORE  # car voxel of no valid instance
            assert at(task, [5, 30, 2]) == io.IGNORE  # noise
        assert at(2, [19, 19, 0]) == io.FREE and at(4, [19, 19, 0]) == io.GSO
        assert at(3, [19, 19, 0]) == io.GSO and at(3, tuple(car)) == io.GMO and at(3, [35, 35, 4]) == io.IGNORE
        assert at(1, tuple(car)) == io.GMO and at(1, [19, 19, 0]) == io.FREE and at(1, [35, 35, 4]) == io.FREE
        assert (labels[1][t] == io.GMO).sum() == 96
    instances = io.read_instances(out, seq, task=2)
    assert set(np.unique(instances)) == {0, 1}


def test_assign_fine_instances_uses_margin_and_nearest_box():
    # box a: x in [-1.2, 0.0] (grown: [-1.4, 0.2]); box b: x in [0.1, 1.3] (grown: [-0.1, 1.5])
    valid, _ = _valid_tokens([[box("a", (-0.6, 0, 0)), box("b", (0.7, 0, 0))] for _ in range(7)])
    instances = sorted(valid.values(), key=lambda i: i.id)
    ijk = np.array([[13, 20, 5], [16, 20, 5], [20, 20, 5], [35, 35, 5]])  # x = -1.3, -0.7, 0.1, 3.1
    flat = GRID.flatten(ijk)
    boxes = [(i.id, i.boxes[0].centre, i.boxes[0].size, i.boxes[0].rotation) for i in instances]
    ids = assign_fine_instances(GRID, flat, np.array([4, 15, 4, 4], np.uint8), boxes, margin=0.2)
    a, b = valid["a"].id, valid["b"].id
    assert ids.tolist() == [a, 0, b, 0]  # -1.3: only in a's grown box; 0.1: in both, nearer b; static: none
    ids = assign_fine_instances(GRID, flat, np.array([4, 15, 4, 4], np.uint8), boxes, margin=0.0)
    assert ids.tolist() == [0, 0, b, 0]


def test_voxel_mean_flow_centre_is_the_mean_of_the_instance_voxels(tmp_path):
    frames = [[box("car", (0.4 * (k - 2) + 0.05, 0.07, 0.0), yaw=0.3)] for k in range(7)]
    built = build(scene(frames), present=2, cfg=config(flow_centre="voxel_mean"))
    boxed = build(scene(frames), present=2)
    for t in range(5):
        index, _ = built.gmo.frame(t)
        np.testing.assert_allclose(built.centres[t + 2, 1], GRID.flat_to_centre(index).mean(axis=0), atol=1e-5)
        assert not np.allclose(built.centres[t + 2, 1], boxed.centres[t + 2, 1], atol=1e-3)
    assert np.all(np.isfinite(built.centres[:, 1]))  # past frames too: the flow at t = 0 needs t = -1


def test_no_past_frames_flow_at_present_points_to_own_centre(tmp_path):
    frames = [[box("car", (0.4 * k, 0.0, 0.0))] for k in range(5)]
    cfg = BuildConfig(grid=SMALL, sequence=SequenceConfig(0, 4), occupancy_grid=SMALL)
    context = SceneContext(scene(frames), cfg, "/nonexistent", False)
    built = build_sequence(context, Window("scene-0001", 0, 0, 4))
    io.write_index(tmp_path, io.DatasetIndex(grid=GRID, num_past=0, num_future=4, source="test", version="v",
                                             dataroot=".", has_fine=False, frame_interval=0.5))
    io.write_sequence(tmp_path, built.meta, built.gmo, built.centres, None)
    index, flow = io.read_flow(tmp_path, built.meta.sequence_id)[0]
    np.testing.assert_allclose(flow, -GRID.index_to_centre(index), atol=1e-5)  # centre at t = 0 is the origin


def test_concatenate_equals_from_frames():
    from cam4docc.io.sparse import SparseFrames

    rng = np.random.default_rng(5)
    frames = [(np.unique(rng.integers(0, GRID.num_voxels, n)), None) for n in (0, 7, 50)]
    frames = [(f, {"instance": rng.integers(1, 9, len(f)).astype(np.uint16)}) for f, _ in frames]
    fast, slow = SparseFrames.concatenate(GRID.shape, frames), SparseFrames.from_frames(GRID.shape, frames)
    np.testing.assert_array_equal(fast.offsets, slow.offsets)
    np.testing.assert_array_equal(fast.index, slow.index)
    np.testing.assert_array_equal(fast.values["instance"], slow.values["instance"])
