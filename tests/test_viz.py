import json

import imageio.v3 as iio
import numpy as np
import pytest
from PIL import Image

from cam4docc import io
from cam4docc.cli import main
from cam4docc.geometry import VoxelGrid, yaw_to_matrix
from cam4docc.io.sparse import SparseFrames
from cam4docc.viz import VizConfig, load_ground_truth, load_prediction, render_sequence
from cam4docc.viz.bev import bev_raster, footprint, motion_arrows, time_colours, top_height, trend_arrows, voxel_pixel
from cam4docc.viz.scene import CAMERA_LAYOUT

GRID = VoxelGrid((-12.8, -12.8, -2.0), (12.8, 12.8, 2.0), 0.2)  # 128 x 128 x 20
NP, NF = 2, 4
SEQ = "scene-0001_0000"
CHANNELS = [c for row in CAMERA_LAYOUT for c in row]


def _camera(channel, path, yaw):
    lidar_from_camera = np.eye(4)
    # Camera looks along its z axis; point it at ``yaw`` in the BEV plane.
    lidar_from_camera[:3, :3] = yaw_to_matrix(yaw) @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    return io.CameraMeta(channel=channel, path=path, width=64, height=36, intrinsic=np.eye(3).tolist(),
                         lidar_from_camera=lidar_from_camera.tolist())


def _box(centre, size=(1.8, 4.0, 1.6)):
    return GRID.voxels_in_box(np.asarray(centre, float), size, np.eye(3))


def write_root(root, with_cameras=True, empty=False, dataroot="data"):
    """A built root of one sequence: car 1 moves +1 m/frame along x, car 2 parks, plus GSO
    (a ground patch and a wall) in the fine labels; six small JPEGs per key frame."""
    io.write_index(root, io.DatasetIndex(grid=GRID, num_past=NP, num_future=NF, source="test", version="v-test",
                                         dataroot=dataroot, has_fine=True, frame_interval=0.5))
    centres = np.full((NP + NF + 1, 3, 3), np.nan, np.float32)
    gmo_frames, fine_frames = [], []
    ground = GRID.flatten(
        np.stack(np.meshgrid(np.arange(10, 120), np.arange(10, 40), [2], indexing="ij"), -1).reshape(-1, 3)
    )
    wall = GRID.flatten(
        np.stack(np.meshgrid(np.arange(20, 100), [110, 111], np.arange(0, 18), indexing="ij"), -1).reshape(-1, 3)
    )
    static = np.unique(np.concatenate([ground, wall]))
    for t in range(-NP, NF + 1):
        moving, parked = np.array([-6.0 + t, 4.0, 0.0]), np.array([5.0, -3.0, 0.0])
        centres[NP + t, 1], centres[NP + t, 2] = moving, parked
        if t < 0:
            continue
        if empty:
            gmo_frames.append((np.zeros(0, np.int64), {"instance": np.zeros(0, np.uint16)}))
            fine_frames.append(
                (np.zeros(0, np.int64), {"cls": np.zeros(0, np.uint8), "instance": np.zeros(0, np.uint16)})
            )
            continue
        a, b = _box(moving), _box(parked)
        index = np.concatenate([a, b])
        instance = np.concatenate([np.full(len(a), 1), np.full(len(b), 2)]).astype(np.uint16)
        gmo_frames.append((index, {"instance": instance}))
        fine_static = np.setdiff1d(static, index)
        fine_index = np.concatenate([index, fine_static])
        cls = np.concatenate([np.full(len(index), 4), np.where(np.isin(fine_static, ground), 11, 15)]).astype(np.uint8)
        fine_frames.append(
            (fine_index, {"cls": cls, "instance": np.concatenate([instance, np.zeros(len(fine_static), np.uint16)])})
        )
    if empty:
        centres[:] = np.nan
    frames = []
    rng = np.random.default_rng(0)
    for t in range(-NP, NF + 1):
        cameras = []
        if with_cameras:
            for k, channel in enumerate(CHANNELS):
                path = f"samples/{channel}/frame{t + NP}.jpg"
                (root / dataroot / "samples" / channel).mkdir(parents=True, exist_ok=True)
                Image.fromarray(rng.integers(0, 255, (36, 64, 3), dtype=np.uint8)).save(root / dataroot / path)
                cameras.append(_camera(channel, path, np.pi / 2 + k))
        frames.append(io.FrameMeta(t=t, sample_token=f"s{t}", timestamp=t * 500000, lidar_token=f"l{t}", lidar_path="x",
                                   global_from_lidar=np.eye(4).tolist(), present_from_lidar=np.eye(4).tolist(),
                                   cameras=cameras))
    instances = [] if empty else [io.InstanceMeta(i, f"inst{i}", "vehicle.car", "car", -NP, NF) for i in (1, 2)]
    meta = io.SequenceMeta(sequence_id=SEQ, split="val", scene_token="tok", scene_name="scene-0001",
                           frames=frames, instances=instances)
    io.write_sequence(root, meta, SparseFrames.from_frames(GRID.shape, gmo_frames), centres,
                      SparseFrames.from_frames(GRID.shape, fine_frames))
    return centres


def write_forecast(pred_dir, root, with_instances=True, with_flow=True, task=1):
    """A forecast equal to the ground truth of ``task``, in the prediction format."""
    occupancy = io.read_labels(root, SEQ, task)
    occupancy[occupancy == io.IGNORE] = io.FREE
    instances = io.read_instances(root, SEQ, task if task in (1, 3) else 4) if with_instances else None
    flow = None
    if with_flow:
        flow = np.zeros((NF + 1, 3) + GRID.shape, np.float32)
        for t, (index, vectors) in enumerate(io.read_flow(root, SEQ, task)):
            flow[t][:, index[:, 0], index[:, 1], index[:, 2]] = vectors.T
    io.write_prediction(pred_dir, SEQ, occupancy, instances=instances, flow=flow)


def _reference_arrows(layers, t, min_motion):
    """Slow reference: loop over groups."""
    rows = []
    for group in sorted(set(layers.instance[t].tolist()) - {0}):
        mask = layers.instance[t] == group
        centre = GRID.flat_to_centre(layers.gmo[t][mask])[:, :2].mean(0)
        flow = layers.flow[t][mask, :2].mean(0)
        if np.linalg.norm(flow) >= min_motion:
            rows.append([*(centre + flow), *(-flow)])
    return np.array(rows).reshape(-1, 4)


def test_ground_truth_layers_and_arrows_follow_the_moving_car(tmp_path):
    centres = write_root(tmp_path)
    gt = load_ground_truth(tmp_path, SEQ, task=1)
    assert gt.num_frames == NF + 1 and gt.gso_is_context and all(len(g) for g in gt.gso)
    for t in range(1, NF + 1):
        arrows = motion_arrows(gt, t, min_motion=0.3)
        np.testing.assert_allclose(arrows, _reference_arrows(gt, t, 0.3), atol=1e-4)
        assert len(arrows) == 1  # the parked car gets no arrow
        # tail at the moving car's centre at t-1, one metre along +x (voxel quantisation aside)
        np.testing.assert_allclose(arrows[0, :2], centres[NP + t - 1, 1, :2], atol=0.15)
        np.testing.assert_allclose(arrows[0, 2:], [1.0, 0.0], atol=0.15)
    trend = trend_arrows(gt, list(range(1, NF + 1)))  # one arrow: centre at t=0 -> centre at t=Nf
    assert trend.shape == (1, 4)
    np.testing.assert_allclose(trend[0, :2], centres[NP, 1, :2], atol=0.15)
    np.testing.assert_allclose(trend[0, 2:], [NF, 0.0], atol=0.15)
    gt3 = load_ground_truth(tmp_path, SEQ, task=3)
    assert not gt3.gso_is_context and all(len(g) for g in gt3.gso)


def test_bev_raster_colours_gmo_voxels_by_time_and_gso_grey(tmp_path):
    write_root(tmp_path)
    gt = load_ground_truth(tmp_path, SEQ, task=3)
    frames = list(range(1, NF + 1))
    colours = time_colours(NF)
    image = bev_raster(gt, frames, colours)
    assert image.shape == (128, 128, 3) and image.dtype == np.uint8
    luminance = colours @ [0.299, 0.587, 0.114]
    assert np.all(np.diff(luminance) > 0)  # dark to light
    for _i, t in enumerate(frames):
        x, y, _ = GRID.unflatten(gt.gmo[t][:1])[0]
        earliest = min(j for j, s in enumerate(frames) if footprint(gt.gmo[s], GRID)[x, y])
        np.testing.assert_array_equal(image[voxel_pixel(GRID, x, y)], np.round(colours[earliest] * 255))
    # the wall (tall GSO) is darker grey than the ground patch; empty columns are white
    wall_px, ground_px = image[voxel_pixel(GRID, 50, 110)], image[voxel_pixel(GRID, 115, 12)]
    assert wall_px[0] == wall_px[1] == wall_px[2] and ground_px[0] == ground_px[1]
    assert wall_px[0] < ground_px[0] < 255
    np.testing.assert_array_equal(image[voxel_pixel(GRID, 2, 125)], [255, 255, 255])
    height = top_height(gt.gso[1], GRID)
    assert height[50, 110] == 17 and height[115, 12] == 2 and height[2, 125] == -1


def test_render_sequence_writes_figure_bev_and_gif(tmp_path):
    root, out, pred_dir = tmp_path / "built", tmp_path / "out", tmp_path / "pred"
    write_root(root)
    write_forecast(pred_dir, root, task=3)
    files = render_sequence(root, SEQ, out, pred_dir=pred_dir, config=VizConfig(task=3, gif=True, dpi=50, crop_3d=10.0))
    assert set(files) == {"figure", "bev_gt", "bev_pred", "gif"}
    figure = iio.imread(files["figure"])
    assert figure.ndim == 3 and figure.shape[1] == 15 * 50 and figure.shape[0] > 400
    bev_gt, bev_pred = iio.imread(files["bev_gt"]), iio.imread(files["bev_pred"])
    assert bev_gt.shape == (128, 128, 3)
    np.testing.assert_array_equal(bev_gt, bev_pred)  # the forecast is the ground truth
    gt = load_ground_truth(root, SEQ, 1)
    x, y, _ = GRID.unflatten(gt.gmo[1][:1])[0]
    assert not np.all(bev_gt[voxel_pixel(GRID, x, y)] == 255)
    gif = iio.imread(files["gif"], index=None)
    assert gif.shape[0] == NF + 1 and gif.shape[1] > 100


def test_forecast_without_instances_groups_by_bev_components(tmp_path):
    root, pred_dir = tmp_path / "built", tmp_path / "pred"
    write_root(root)
    write_forecast(pred_dir, root, with_instances=False)
    pred = load_prediction(pred_dir, SEQ, GRID)
    assert pred.instance[1] is None
    assert len(trend_arrows(pred, list(range(1, NF + 1)))) == NF  # per-frame without ids
    for t in range(1, NF + 1):
        arrows = motion_arrows(pred, t)
        assert len(arrows) == 1
        np.testing.assert_allclose(arrows[0, 2:], [1.0, 0.0], atol=0.15)
    occupancy = io.read_labels(root, SEQ, 1)
    flow = np.full((NF + 1, 3) + GRID.shape, np.nan, np.float32)  # a broken forecast: NaN flow is refused
    with pytest.raises(ValueError, match="non-finite flow"):
        io.write_prediction(pred_dir, SEQ, occupancy, flow=flow)
    write_forecast(pred_dir, root, with_flow=False)
    assert len(motion_arrows(load_prediction(pred_dir, SEQ, GRID), 2)) == 0


def test_empty_scene_without_cameras_renders(tmp_path):
    write_root(tmp_path, with_cameras=False, empty=True)
    files = render_sequence(tmp_path, SEQ, tmp_path / "out", config=VizConfig(gif=True, dpi=40))
    assert set(files) == {"figure", "bev_gt", "gif"}
    assert np.all(iio.imread(files["bev_gt"]) == 255)
    assert iio.imread(files["figure"]).shape[1] == 15 * 40


def test_cli_writes_config_and_json_and_reports_bad_input(tmp_path, capsys):
    root, out = tmp_path / "built", tmp_path / "out"
    write_root(root)
    assert main(["viz", "--data", str(root), "--sequence", SEQ, "--task", "4", "--out", str(out), "--dpi", "40",
                 "viz.max_points_3d=100"]) == 0
    result = json.loads((out / "viz.json").read_text())
    assert "max_points_3d: 100" in (out / "viz_config.yaml").read_text() and set(result["files"][SEQ]) == {
        "figure",
        "bev_gt",
    }
    assert main(["viz", "--data", str(root), "--sequence", SEQ, "--out", str(out), "viz.colour=red"]) == 2
    assert "viz.colour" in capsys.readouterr().err
    assert main(["viz", "--data", str(root), "--sequence", "nope", "--out", str(out)]) == 2
    assert "nope" in capsys.readouterr().err
    (root / "data" / "samples" / "CAM_BACK" / "frame2.jpg").unlink()
    assert main(["viz", "--data", str(root), "--sequence", SEQ, "--out", str(out)]) == 2
    assert "CAM_BACK" in capsys.readouterr().err
    assert main(["viz", "--data", str(root), "--sequence", SEQ, "--out", str(out), "--no-cameras", "--dpi", "40"]) == 0


def test_forecast_on_another_grid_is_refused(tmp_path):
    root, pred_dir = tmp_path / "built", tmp_path / "pred"
    write_root(root)
    io.write_prediction(pred_dir, SEQ, np.zeros((NF + 1, 8, 8, 4), np.uint8))
    with pytest.raises(io.LabelFormatError, match="grid"):
        render_sequence(root, SEQ, tmp_path / "out", pred_dir=pred_dir, config=VizConfig(cameras=False))
