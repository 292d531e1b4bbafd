import itertools

import numpy as np
import pytest
import torch
from scipy import ndimage

from cam4docc.geometry import VoxelGrid, yaw_to_matrix
from cam4docc.instances import (
    InstanceConfig,
    assign_nearest,
    find_centres,
    predict_instances,
    track_flat,
    track_instances,
)

GRID = VoxelGrid((-8.0, -8.0, -1.0), (8.0, 8.0, 1.0), 0.2)  # 80 x 80 x 10


def gt_scene(tracks, grid=GRID, num_future=4):
    """Ground-truth GMO voxels, ids and backward centripetal flow (metres) of boxes.

    tracks: id -> list over t = -1..num_future of (centre (3,), size (w, l, h), yaw) or None.
    Returns per t = 0..num_future: flat indices, ids, flow M x 3 metres."""
    frames = []
    for t in range(num_future + 1):
        flat, ids, flow = [], [], []
        for instance, boxes in tracks.items():
            box, previous = boxes[t + 1], boxes[t]
            if box is None:
                continue
            index = grid.voxels_in_box(box[0], box[1], yaw_to_matrix(box[2]))
            target = np.asarray(previous[0] if previous is not None else box[0], np.float64)
            flat.append(index)
            ids.append(np.full(len(index), instance))
            flow.append(target - grid.flat_to_centre(index))
        flat = np.concatenate(flat) if flat else np.zeros(0, np.int64)
        ids = np.concatenate(ids) if ids else np.zeros(0, np.int64)
        flow = np.concatenate(flow) if flow else np.zeros((0, 3))
        order = np.argsort(flat, kind="stable")  # later boxes win where they overlap
        flat, first = np.unique(flat[order][::-1], return_index=True)
        frames.append((flat, ids[order][::-1][first], flow[order][::-1][first].astype(np.float32)))
    return frames


def moving_car(start, velocity, yaw=0.0, size=(1.8, 4.2, 1.4), present=None, num_future=4):
    present = present or range(-1, num_future + 1)
    return [
        ((np.asarray(start) + t * np.asarray(velocity)), size, yaw) if t in present else None
        for t in range(-1, num_future + 1)
    ]


def assert_same_partition(gt_frames, predicted):
    """Predicted ids equal ground-truth ids up to one renaming that holds for every frame."""
    mapping = {}
    for t, ((flat, gt_ids, _), (index, values)) in enumerate(
        zip(gt_frames, (predicted.frame(t) for t in range(predicted.num_frames)))
    ):
        np.testing.assert_array_equal(index, flat)
        for gt_id, pred_id in zip(gt_ids.tolist(), values["instance"].tolist()):
            assert pred_id != 0, f"t={t}: a GMO voxel of instance {gt_id} got no id"
            assert mapping.setdefault(gt_id, pred_id) == pred_id, f"t={t}: instance {gt_id} changed id"
    assert len(set(mapping.values())) == len(mapping), "two instances share an id"
    return mapping


def run_gt(frames, config=None):
    return track_flat([f for f, _, _ in frames], [w for _, _, w in frames], GRID, config=config)


def test_ground_truth_flow_recovers_instances():
    tracks = {
        1: moving_car((-5.0, -4.0, 0.0), (1.0, 0.0, 0.0)),
        2: moving_car((3.0, 3.0, 0.0), (0.0, -1.2, 0.0), yaw=np.pi / 2),
        3: moving_car((-4.0, 4.0, 0.0), (0.3, 0.2, 0.0), yaw=0.6, size=(0.6, 0.6, 1.7)),  # pedestrian
        4: moving_car((5.0, -5.0, 0.0), (0.0, 0.0, 0.0), present=range(0, 5)),  # first seen at t = 0
    }
    frames = gt_scene(tracks)
    mapping = assert_same_partition(frames, run_gt(frames))
    assert sorted(mapping) == [1, 2, 3, 4]


def test_two_instances_passing_close_keep_their_ids():
    # Opposite lanes, 0.4 m gap between the sides; they pass each other at t = 2.
    tracks = {
        1: moving_car((-6.0, -1.1, 0.0), (3.0, 0.0, 0.0)),
        2: moving_car((6.0, 1.1, 0.0), (-3.0, 0.0, 0.0), yaw=np.pi),
    }
    frames = gt_scene(tracks)
    assert_same_partition(frames, run_gt(frames))


def test_instance_only_at_present_then_gone():
    tracks = {
        1: moving_car((-4.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
        # Leaves after t = 0; a second car then drives through where it stood.
        2: moving_car((2.0, 0.0, 0.0), (0.0, 0.0, 0.0), present=range(-1, 1)),
        3: moving_car((2.0, 4.5, 0.0), (0.0, -1.5, 0.0), yaw=np.pi / 2),
    }
    frames = gt_scene(tracks)
    predicted = run_gt(frames)
    mapping = assert_same_partition(frames, predicted)
    for t in range(1, 5):
        assert mapping[2] not in predicted.frame(t)[1]["instance"]


def test_empty_and_zero_instance_scenes():
    empty = [(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3), np.float32))] * 5
    predicted = run_gt(empty)
    assert predicted.num_frames == 5 and len(predicted.index) == 0
    # No centre at t = 0 (nothing there), objects later: they get no id rather than a crash.
    later = gt_scene({1: moving_car((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), present=range(2, 5))})
    values = run_gt(later).values["instance"]
    assert len(values) > 0 and np.all(values == 0)


def test_non_finite_inputs_give_no_id_instead_of_crashing():
    frames = gt_scene(
        {1: moving_car((-2.0, 0.0, 0.0), (1.0, 0.0, 0.0)), 2: moving_car((3.0, 4.0, 0.0), (0.0, -0.5, 0.0))}
    )
    flows = [w.copy() for _, _, w in frames]
    flows[2][:5] = np.nan
    probability = [np.ones(len(f)) for f, _, _ in frames]
    probability[1][:3] = np.nan
    predicted = track_flat([f for f, _, _ in frames], flows, GRID, probability=probability)
    assert np.all(predicted.frame(2)[1]["instance"][:5] == 0)
    assert np.all(predicted.frame(1)[1]["instance"][:3] == 0)
    assert np.all(predicted.frame(2)[1]["instance"][5:] > 0)


def test_dense_path_equals_sparse_path_and_batches():
    frames = gt_scene(
        {1: moving_car((-5.0, -2.0, 0.0), (2.0, 0.0, 0.0)), 2: moving_car((4.0, 3.0, 0.0), (-1.0, -1.0, 0.0), yaw=0.8)}
    )
    sparse = run_gt(frames).to_dense("instance", np.int64, 0)
    probability = np.zeros((5,) + GRID.shape, np.float32)
    flow = np.zeros((5, 3) + GRID.shape, np.float32)
    for t, (flat, _, w) in enumerate(frames):
        probability[t].reshape(-1)[flat] = 1.0
        flow[t].reshape(3, -1)[:, flat] = (w / GRID.voxel_size).T
    probability[:, 0, 0, 0] = 0.3  # below the threshold: background
    dense = predict_instances(
        torch.from_numpy(np.stack([probability, probability])), torch.from_numpy(np.stack([flow, flow]))
    )
    assert dense.shape == (2, 5) + GRID.shape and dense.dtype == torch.int32
    np.testing.assert_array_equal(dense[0].numpy(), sparse)
    np.testing.assert_array_equal(dense[1].numpy(), sparse)
    with pytest.raises(ValueError, match="does not match"):
        predict_instances(torch.zeros(1, 5, 4, 4, 4), torch.zeros(1, 5, 3, 4, 4, 5))


def reference_find_centres(points, weights, config):
    """Slow, obvious version of find_centres: a dense mass grid, window sums by convolution,
    peaks among occupied cells, then greedy Fast NMS in a Python loop."""
    cells = np.floor(points).astype(int)
    lo = cells.min(axis=0) - config.window
    shape = tuple(cells.max(axis=0) - lo + config.window + 1)
    mass = np.zeros(shape)
    moment = np.zeros(shape + (3,))
    np.add.at(mass, tuple((cells - lo).T), weights)
    np.add.at(moment, tuple((cells - lo).T), points * weights[:, None])
    kernel = np.ones((config.window,) * 3)
    window_mass = ndimage.convolve(mass, kernel, mode="constant")
    window_moment = np.stack([ndimage.convolve(moment[..., d], kernel, mode="constant") for d in range(3)], -1)
    half = config.window // 2
    peaks = []
    for cell in zip(*np.nonzero(mass)):
        neighbours = [tuple(np.add(cell, o)) for o in itertools.product(range(-half, half + 1), repeat=3)]
        best = max(window_mass[n] for n in neighbours if mass[n] > 0)
        if window_mass[cell] >= best and window_mass[cell] >= config.min_mass:
            peaks.append((window_mass[cell], window_moment[cell] / window_mass[cell]))
    peaks.sort(key=lambda p: -p[0])
    kept = [
        p for i, p in enumerate(peaks) if not any(np.linalg.norm(q[1] - p[1]) < config.nms_radius for q in peaks[:i])
    ]
    return np.array([p[1] for p in kept]).reshape(-1, 3)[: config.max_instances]


@pytest.mark.parametrize("seed,window", [(0, 3), (1, 3), (2, 5), (3, 1)])
def test_find_centres_matches_slow_reference(seed, window):
    rng = np.random.default_rng(seed)
    blobs = rng.uniform(0, 30, size=(6, 3))
    points = np.concatenate([b + rng.normal(scale=1.0, size=(40, 3)) for b in blobs] + [rng.uniform(0, 30, (30, 3))])
    weights = rng.uniform(0.2, 1.0, len(points))
    config = InstanceConfig(window=window, min_mass=1.5, nms_radius=2.5, max_instances=5)
    centres, scores = find_centres(torch.from_numpy(points).float(), torch.from_numpy(weights).float(), config)
    expected = reference_find_centres(points.astype(np.float32).astype(np.float64), weights.astype(np.float32), config)
    assert len(centres) == len(expected) <= 5
    assert torch.all(scores[:-1] >= scores[1:])
    np.testing.assert_allclose(centres.numpy(), expected, atol=1e-4)


def test_find_centres_edge_cases():
    config = InstanceConfig()
    centres, scores = find_centres(torch.zeros(0, 3), torch.zeros(0), config)
    assert centres.shape == (0, 3) and scores.shape == (0,)
    nan = torch.tensor([[np.nan, 0.0, 0.0], [1e30, 0, 0]])
    assert len(find_centres(nan, torch.ones(2), config)[0]) == 0
    # A ground-truth-like pile of votes split across a voxel boundary gives one centre.
    points = torch.tensor([[4.9999, 2.5, 2.5], [5.0001, 2.5, 2.5]] * 20)
    centres, _ = find_centres(points, torch.ones(40), config)
    assert len(centres) == 1
    np.testing.assert_allclose(centres[0].numpy(), [5.0, 2.5, 2.5], atol=1e-4)


def test_probability_heatmap_finds_peaked_blobs():
    centres_true = np.array([[5, 5, 3], [15, 6, 3], [8, 16, 4]])
    coords = np.stack(np.meshgrid(*[np.arange(20)] * 2, np.arange(8), indexing="ij"), -1).reshape(-1, 3)
    distance = np.linalg.norm(coords[:, None] - centres_true[None], axis=-1).min(axis=1)
    probability = np.exp(-(distance**2) / 4.0)
    config = InstanceConfig(heatmap="probability", foreground_threshold=0.3, nms_radius=2.0, min_mass=2.0)
    ids = track_instances(
        [torch.from_numpy(coords)], [torch.from_numpy(probability).float()], [torch.zeros(len(coords), 3)], config
    )[0]
    assert set(ids.unique().tolist()) == {0, 1, 2, 3}
    for centre in centres_true:
        near = np.linalg.norm(coords - centre, axis=1) < 1.5
        assert len(set(ids[torch.from_numpy(near)].tolist())) == 1


def test_assign_nearest_matches_brute_force():
    rng = np.random.default_rng(3)
    points, centres = rng.normal(size=(500, 3)) * 5, rng.normal(size=(7, 3)) * 5
    expected = np.linalg.norm(points[:, None] - centres[None], axis=-1).argmin(axis=1)
    got = assign_nearest(torch.from_numpy(points), torch.from_numpy(centres), chunk=64)
    np.testing.assert_array_equal(got.numpy(), expected)
    far = assign_nearest(torch.from_numpy(points), torch.from_numpy(centres), max_distance=0.5)
    distance = np.linalg.norm(points[:, None] - centres[None], axis=-1).min(axis=1)
    np.testing.assert_array_equal(far.numpy() >= 0, distance <= 0.5)
    assert torch.all(assign_nearest(torch.zeros(4, 3), torch.zeros(0, 3)) == -1)


def test_config_is_checked():
    with pytest.raises(ValueError, match="heatmap"):
        InstanceConfig(heatmap="centreness")
    with pytest.raises(ValueError, match="window"):
        InstanceConfig(window=2)
    with pytest.raises(ValueError, match="same number"):
        track_instances([torch.zeros(0, 3)], [], [], None)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU")
def test_gpu_matches_cpu():
    frames = gt_scene(
        {1: moving_car((-5.0, -1.1, 0.0), (3.0, 0.0, 0.0)), 2: moving_car((5.0, 1.1, 0.0), (-3.0, 0.0, 0.0))}
    )
    flats, flows = [f for f, _, _ in frames], [w for _, _, w in frames]
    cpu = track_flat(flats, flows, GRID).values["instance"]
    gpu = track_flat(flats, flows, GRID, device="cuda").values["instance"]
    np.testing.assert_array_equal(cpu, gpu)


def test_ground_truth_through_pipeline_scores_vpq_100():
    from cam4docc.io.sparse import SparseFrames
    from cam4docc.metrics import VPQ

    tracks = {
        1: moving_car((-6.0, -1.1, 0.0), (3.0, 0.0, 0.0)),
        2: moving_car((6.0, 1.1, 0.0), (-3.0, 0.0, 0.0), yaw=np.pi),
        3: moving_car((2.0, 5.0, 0.0), (0.0, 0.0, 0.0), present=range(-1, 1)),
        4: moving_car((-4.0, 5.0, 0.0), (0.4, 0.1, 0.0), size=(0.6, 0.6, 1.7)),
    }
    frames = gt_scene(tracks)
    gt = SparseFrames.from_frames(GRID.shape, [(f, {"instance": i.astype(np.int32)}) for f, i, _ in frames])
    metric = VPQ(num_future=4)
    metric.update(gt, run_gt(frames))
    result = metric.compute()
    assert result["VPQ"] == pytest.approx(100.0)
    # Swapping two ids from t = 2 on is a tracking error, and VPQ sees it.
    swapped = run_gt(frames)
    lo = swapped.offsets[2]
    ids = swapped.values["instance"][lo:]
    a, b = np.unique(ids)[:2]
    swapped.values["instance"][lo:] = np.where(ids == a, b, np.where(ids == b, a, ids))
    metric = VPQ(num_future=4)
    metric.update(gt, swapped)
    assert metric.compute()["VPQ"] < 90.0


def test_instances_from_stored_forecast_matches_sparse_path():
    from cam4docc.instances import instances_from_forecast

    frames = gt_scene(
        {1: moving_car((-5.0, -2.0, 0.0), (2.0, 0.0, 0.0)), 2: moving_car((4.0, 3.0, 0.0), (0.0, -1.0, 0.0))}
    )
    occupancy = np.zeros((5,) + GRID.shape, np.uint8)
    flow = np.zeros((5, 3) + GRID.shape, np.float32)
    for t, (flat, _, w) in enumerate(frames):
        occupancy[t].reshape(-1)[flat] = 1
        flow[t].reshape(3, -1)[:, flat] = w.T
    occupancy[:, :, :, 0] = 2  # GSO ground: never an instance
    ids = instances_from_forecast(occupancy, flow, GRID)
    np.testing.assert_array_equal(ids, run_gt(frames).to_dense("instance", np.int32, 0))
    assert not np.any(ids[:, :, :, 0])
    with pytest.raises(ValueError, match="do not match"):
        instances_from_forecast(occupancy, flow[:, :2], GRID)


def test_vpq_100_on_built_synthetic_world(mini_world, tmp_path):
    """Built labels of the synthetic nuScenes world (all eight GMO classes, track gaps): their
    occupancy and flow through the pipeline reproduce their instances."""
    from cam4docc import io
    from cam4docc.builder.config import BuildConfig
    from cam4docc.builder.runner import run_build
    from cam4docc.metrics import VPQ
    from cam4docc.sources.nuscenes import NuScenesSource

    run_build(
        NuScenesSource(mini_world.dataroot, mini_world.version), tmp_path / "built", BuildConfig(), progress=False
    )
    metric = VPQ(num_future=4)
    for sequence_id in io.list_sequences(tmp_path / "built"):
        labels = io.SequenceLabels(tmp_path / "built", sequence_id)
        flow = labels.flow(1)
        metric.update(
            labels.sparse_instances(1), track_flat([f for f, _ in flow], [w for _, w in flow], labels.index.grid)
        )
    result = metric.compute()
    assert sum(result["VPQ_counts"]["TP"]) > 0
    assert result["VPQ"] == pytest.approx(100.0)


def test_noisy_flow_still_gives_one_id_per_instance():
    tracks = {
        1: moving_car((-5.0, -3.0, 0.0), (1.5, 0.0, 0.0)),
        2: moving_car((4.0, 3.0, 0.0), (-1.0, -0.5, 0.0), yaw=0.5),
        3: moving_car((-4.0, 5.0, 0.0), (0.3, 0.0, 0.0), size=(0.7, 0.7, 1.7)),
    }
    frames = gt_scene(tracks)
    rng = np.random.default_rng(0)
    noisy = [w + rng.normal(scale=1.5 * GRID.voxel_size, size=w.shape).astype(np.float32) for _, _, w in frames]
    predicted = track_flat([f for f, _, _ in frames], noisy, GRID)
    wrong = total = 0
    for t, (_, truth, _) in enumerate(frames):
        ids = predicted.frame(t)[1]["instance"]
        assert len(np.unique(ids)) == len(np.unique(truth))
        for k in np.unique(truth):
            values, counts = np.unique(ids[truth == k], return_counts=True)
            wrong += counts.sum() - counts.max()
            total += counts.sum()
    assert wrong <= 0.01 * total
    # Without a mass threshold, the stray votes of the noise become false centres.
    loose = track_flat([f for f, _, _ in frames], noisy, GRID, config=InstanceConfig(min_mass=1.0, window=3))
    assert len(np.unique(loose.frame(0)[1]["instance"])) > 3
