"""Data loader: image geometry, depth targets, block-mode labels, flow, the Dataset and loader.

``make_built_root`` writes a tiny hand-made built root (also used by the engine tests)."""

from __future__ import annotations

import itertools
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from PIL import Image

from cam4docc import io
from cam4docc.data import DataConfig, DataError, InputSpec, OccupancyDataset, collate, make_loader, select_subset
from cam4docc.data.images import apply_transform, choose_transform
from cam4docc.data.targets import (
    block_counts,
    depth_image,
    downsample_flow,
    downsample_labels,
    mode_from_counts,
    occupied_from_counts,
)
from cam4docc.geometry import (
    VoxelGrid,
    invert_transform,
    make_transform,
    project_to_image,
    transform_points,
    yaw_to_matrix,
)

GRID = VoxelGrid((-1.6, -1.6, -0.8), (1.6, 1.6, 0.8), 0.2)  # 16 x 16 x 8
SOURCE_HW = (24, 40)
CAMERAS = ("CAM_FRONT", "CAM_BACK")
# camera (x right, y down, z forward) -> LIDAR_TOP: front looks along +x, back along -x
CAMERA_ROTATIONS = {
    "CAM_FRONT": np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]),
    "CAM_BACK": np.array([[0.0, 0, -1], [1, 0, 0], [0, -1, 0]]),
}
INTRINSIC = np.array([[20.0, 0, 19.5], [0, 20.0, 11.5], [0, 0, 1]])
SPEED = 0.4  # metres per frame of the one moving box


def make_built_root(
    root: Path, num_sequences: int = 1, num_past: int = 1, num_future: int = 2, empty: bool = False,
    grid: VoxelGrid = GRID, seed: int = 0, box_size: tuple[float, float, float] = (1.0, 1.2, 1.0),
    source_hw: tuple[int, int] = SOURCE_HW,
) -> list[str]:
    """Write a built root with ``num_sequences`` train sequences (and one val sequence): two
    cameras, PNG images that show where the box is, a LiDAR sweep, one box moving along +x while
    the ego car moves along +x too. Returns the train sequence ids."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    io.write_index(root, io.DatasetIndex(grid=grid, num_past=num_past, num_future=num_future, source="test",
                                         version="v-test", dataroot="raw", has_fine=False, frame_interval=0.5))
    ids = []
    for number in range(num_sequences + 1):
        split = "train" if number < num_sequences else "val"
        sequence_id = f"scene-{number:04d}_0000"
        frames = []
        for t in range(-num_past, num_future + 1):
            # ego at x = 0.3 t (global), yawing 0.05 rad per frame; the present pose is the identity,
            # so present <- frame t equals global <- frame t
            global_from_lidar = make_transform(yaw_to_matrix(0.05 * t), [0.3 * t, 0.0, 0.0])
            present_from_lidar = global_from_lidar
            cameras = []
            for channel in CAMERAS:
                path = f"samples/{channel}/{sequence_id}_{t + num_past}.png"
                if t <= 0:
                    image = rng.integers(0, 255, tuple(source_hw) + (3,), dtype=np.uint8)
                    image[:, : 4 + 4 * (t + num_past)] = 255  # a bright band that grows with time
                    (root / "raw" / path).parent.mkdir(parents=True, exist_ok=True)
                    iio.imwrite(root / "raw" / path, image)
                cameras.append(io.CameraMeta(channel=channel, path=path, width=source_hw[1], height=source_hw[0],
                                             intrinsic=INTRINSIC.tolist(),
                                             lidar_from_camera=make_transform(CAMERA_ROTATIONS[channel],
                                                                              [0.1, 0, 0]).tolist()))
            lidar_path = f"samples/LIDAR_TOP/{sequence_id}_{t + num_past}.pcd.bin"
            if t == 0:
                points = np.concatenate([rng.uniform([-8, -3, -1], [8, 3, 2], size=(400, 3)),
                                         rng.uniform(0, 1, size=(400, 2))], axis=1).astype(np.float32)
                (root / "raw" / lidar_path).parent.mkdir(parents=True, exist_ok=True)
                points.tofile(root / "raw" / lidar_path)
            frames.append(io.FrameMeta(t=t, sample_token=f"s{t}", timestamp=500000 * t, lidar_token=f"l{t}",
                                       lidar_path=lidar_path, global_from_lidar=global_from_lidar.tolist(),
                                       present_from_lidar=present_from_lidar.tolist(), cameras=cameras))
        centres = np.full((num_past + num_future + 1, 2, 3), np.nan, np.float32)
        gmo_frames = []
        for t in range(num_past + num_future + 1):
            centre = np.array([-0.8 + SPEED * (t - num_past), 0.1 * number, 0.0])
            centres[t, 1] = centre
            if t >= num_past:
                flat = np.zeros(0, np.int64) if empty else grid.voxels_in_box(centre, box_size, np.eye(3))
                gmo_frames.append((flat, {"instance": np.ones(len(flat), np.uint16)}))
        if empty:
            centres[:] = np.nan
        instances = [] if empty else [io.InstanceMeta(id=1, instance_token="i1", category="vehicle.car",
                                                      gmo_class="car", first_t=-num_past, last_t=num_future)]
        meta = io.SequenceMeta(sequence_id=sequence_id, split=split, scene_token=f"tok{number}",
                               scene_name=f"scene-{number:04d}", frames=frames, instances=instances)
        io.write_sequence(root, meta, io.SparseFrames.from_frames(grid.shape, gmo_frames), centres)
        if split == "train":
            ids.append(sequence_id)
    return ids


def spec(num_past=1, num_future=2, image_size=(16, 32), factor=2) -> InputSpec:
    return InputSpec(image_size=image_size, cameras=CAMERAS, num_past=num_past, num_future=num_future,
                     voxel_factor=factor)


# --------------------------------------------------------------------------- images
@pytest.mark.parametrize("size,seed", [((13, 23), None), ((31, 53), None), ((16, 32), 3)])
def test_intrinsics_follow_pil_resampling(size, seed):
    """An image whose red channel is the source column and green the source row: after the
    transform, each pixel's value is the source coordinate the intrinsics say it shows."""
    source_h, source_w = 120, 200
    u, v = np.meshgrid(np.arange(source_w), np.arange(source_h))
    image = np.stack([u, v * 2, np.zeros_like(u)], axis=-1).astype(np.uint8)
    rng = None if seed is None else np.random.default_rng(seed)
    transform = choose_transform((source_h, source_w), size, rng, (-0.06, 0.11))
    out = apply_transform(Image.fromarray(image), transform, (0.0, 0.0, 0.0), (1 / 255,) * 3).numpy()
    assert out.shape == (3,) + size
    a = transform.intrinsic_matrix()
    uu, vv = np.meshgrid(np.arange(size[1]), np.arange(size[0]))
    # invert A: source coordinate of each output pixel centre
    source = np.linalg.solve(a, np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)]))
    margin = 1.5 * source_w / transform.resized[1] + 1  # PIL's filter support reaches the border
    inside = (source[0] > margin) & (source[0] < source_w - 1 - margin)
    inside &= (source[1] > margin) & (source[1] < source_h - 1 - margin)
    assert inside.sum() > 50
    err_u = out[0].ravel()[inside] - source[0][inside]
    err_v = out[1].ravel()[inside] / 2 - source[1][inside]
    assert abs(err_u.mean()) < 0.1 and abs(err_v.mean()) < 0.1  # a half-pixel slip would be >= 0.25
    assert np.abs(err_u).max() < 0.75


def test_deterministic_transform_covers_and_keeps_bottom():
    transform = choose_transform((900, 1600), (256, 704), None, (0.0, 0.0))
    assert transform.resized[1] == 704 and transform.resized[0] >= 256
    assert transform.offset == (0, transform.resized[0] - 256)


# --------------------------------------------------------------------------- depth
def test_depth_image_keeps_nearest_point_per_pixel_like_slow_reference():
    rng = np.random.default_rng(0)
    points = rng.uniform([-10, -10, -2], [10, 10, 2], size=(3000, 3))
    points = np.concatenate([points, points[:500] * 1.5])  # same rays, farther: must lose
    extrinsic = make_transform(CAMERA_ROTATIONS["CAM_FRONT"], [0.2, 0.1, 0.3])
    intrinsic = np.array([[8.0, 0, 15.5], [0, 8.0, 7.5], [0, 0, 1]])
    fast = depth_image(points, extrinsic, intrinsic, (16, 32), min_depth=0.5)
    slow = np.zeros((16, 32), np.float32)
    camera = transform_points(invert_transform(extrinsic), points)
    for point in camera:
        if point[2] < 0.5:
            continue
        pixel, depth = project_to_image(point[None], intrinsic)
        col, row = int(np.floor(pixel[0, 0] + 0.5)), int(np.floor(pixel[0, 1] + 0.5))
        if 0 <= row < 16 and 0 <= col < 32 and (slow[row, col] == 0 or depth[0] < slow[row, col]):
            slow[row, col] = depth[0]
    np.testing.assert_allclose(fast, slow, rtol=1e-6)
    assert (fast > 0).sum() > 50
    assert not depth_image(np.zeros((0, 3)), extrinsic, intrinsic, (16, 32), 0.5).any()
    behind = np.array([[-5.0, 0, 0]])  # behind the front camera
    assert not depth_image(behind, extrinsic, intrinsic, (16, 32), 0.5).any()


# --------------------------------------------------------------------------- labels
def test_block_mode_rule_on_hand_made_counts():
    counts = np.array([
        [60, 4, 0, 0],    # clear free
        [20, 44, 0, 0],   # clear GMO
        [32, 32, 0, 0],   # tie -> ambiguous
        [30, 31, 0, 3],   # ignored voxels could flip it -> ambiguous
        [10, 10, 4, 40],  # mostly ignore -> ambiguous
        [0, 0, 64, 0],    # GSO
        [20, 30, 10, 4],  # GMO leads by 10 > 4 ignored
    ])
    np.testing.assert_array_equal(mode_from_counts(counts), [0, 1, 255, 255, 255, 2, 1])


def _slow_downsample(dense: np.ndarray, factor: int) -> np.ndarray:
    nx, ny, nz = (s // factor for s in dense.shape)
    out = np.zeros((nx, ny, nz), np.uint8)
    for i, j, k in itertools.product(range(nx), range(ny), range(nz)):
        block = dense[i * factor:(i + 1) * factor, j * factor:(j + 1) * factor, k * factor:(k + 1) * factor]
        counts = {c: int((block == c).sum()) for c in (0, 1, 2)}
        ignored = int((block == 255).sum())
        ranked = sorted(counts.values(), reverse=True)
        winner = max(counts, key=lambda c: (counts[c], -c))
        out[i, j, k] = winner if ranked[0] - ranked[1] > ignored else 255
    return out


def test_occupied_rule_keeps_any_non_free_block():
    counts = np.array([
        [64, 0, 0, 0],    # all free
        [60, 4, 0, 0],    # a few GMO voxels -> GMO
        [1, 0, 63, 0],    # GSO
        [30, 17, 17, 0],  # tie -> GMO
        [40, 4, 10, 10],  # GSO most frequent non-free (tie with ignore -> GSO)
        [40, 4, 2, 18],   # mostly ignored non-free -> ignore
        [63, 1, 0, 0],    # one lone voxel -> ignore
        [0, 1, 0, 0],     # a one-voxel block (factor 1) keeps its voxel
    ])
    np.testing.assert_array_equal(occupied_from_counts(counts), [0, 1, 2, 1, 2, 255, 255, 1])


def _slow_occupied_downsample(dense: np.ndarray, factor: int) -> np.ndarray:
    """OpenOccupancy's formulation: free voxels get distinct negative values so they never form
    the mode, torch.mode picks the most frequent value (the smallest on ties), negative -> 255."""
    nx, ny, nz = (s // factor for s in dense.shape)
    blocks = torch.from_numpy(dense.astype(np.int64)).reshape(nx, factor, ny, factor, nz, factor)
    blocks = blocks.permute(0, 2, 4, 1, 3, 5).reshape(-1, factor**3).clone()
    empty = blocks.sum(-1) == 0
    for row in torch.nonzero(~empty).flatten().tolist():
        free = blocks[row] == 0
        blocks[row, free] = -torch.arange(1, int(free.sum()) + 1)
    out = torch.where(empty, 0, torch.mode(blocks, dim=-1).values)
    return torch.where(out < 0, 255, out).numpy().astype(np.uint8).reshape(nx, ny, nz)


@pytest.mark.parametrize("rule, slow", [("majority", _slow_downsample), ("occupied", _slow_occupied_downsample)])
def test_downsample_labels_matches_dense_reference(rule, slow):
    rng = np.random.default_rng(1)
    dense = rng.choice(np.array([0, 1, 2, 255], np.uint8), p=[0.55, 0.2, 0.2, 0.05], size=(3,) + GRID.shape)
    dense[1, :4, :4, :4] = 1  # a solid block
    dense[2] = np.where(rng.random(GRID.shape) < 0.05, dense[2], 0)  # sparse: lone voxels, free blocks
    sparse = io.SparseFrames.from_dense(dense, "label", background=0)
    fast = downsample_labels(sparse, GRID, 2, rule)
    assert fast.shape == (3, 8, 8, 4) and fast.dtype == np.uint8
    for t in range(3):
        np.testing.assert_array_equal(fast[t], slow(dense[t], 2))
    assert (fast[1, :2, :2, :2] == 1).all()
    with pytest.raises(ValueError, match="unknown class"):
        block_counts(GRID, np.array([0]), np.array([7], np.uint8), 2)
    with pytest.raises(ValueError, match="block rule"):
        downsample_labels(sparse, GRID, 2, "max")


def test_downsample_flow_is_block_mean_in_model_voxels():
    rng = np.random.default_rng(2)
    flat = np.sort(rng.choice(GRID.num_voxels, 200, replace=False))
    vectors = rng.normal(size=(200, 3)).astype(np.float32)
    fast = downsample_flow([(flat, vectors), (np.zeros(0, np.int64), np.zeros((0, 3), np.float32))], GRID, 2)
    assert fast.shape == (2, 3, 8, 8, 4)
    slow = np.zeros((3, 8, 8, 4))
    count = np.zeros((8, 8, 4))
    for index, vector in zip(GRID.unflatten(flat), vectors):
        slow[(slice(None),) + tuple(index // 2)] += vector
        count[tuple(index // 2)] += 1
    slow = np.where(count > 0, slow / np.maximum(count, 1), 0) / 0.4
    np.testing.assert_allclose(fast[0], slow, rtol=1e-5, atol=1e-6)
    assert not fast[1].any()


# --------------------------------------------------------------------------- dataset
def test_item_follows_the_batch_contract(tmp_path):
    make_built_root(tmp_path)
    dataset = OccupancyDataset(tmp_path, "train", 1, spec(), DataConfig(augment=False))
    assert len(dataset) == 1
    item = dataset[0]
    assert item["images"].shape == (2, 2, 3, 16, 32) and item["images"].dtype == torch.float32
    assert item["intrinsics"].shape == (2, 2, 3, 3)
    assert item["lidar_from_camera"].shape == (2, 2, 4, 4)
    assert item["present_from_lidar"].shape == (2, 4, 4)
    assert item["depth"].shape == (2, 16, 32) and (item["depth"] > 0).any()
    assert item["labels"].shape == (3, 8, 8, 4) and item["labels"].dtype == torch.int64
    assert item["flow"].shape == (3, 3, 8, 8, 4)
    assert item["flow_mask"].dtype == torch.bool and item["flow_mask"].any()
    assert torch.equal(item["flow_mask"], item["labels"] == 1)
    # ego moved 0.3 m along global x and yawed 0.05 rad per frame; seen from frame t = -1
    # (yaw -0.05) the step is rotated by +0.05. The first frame has no predecessor.
    np.testing.assert_allclose(item["relative_pose"][0].numpy(), 0)
    expected = [0.3 * np.cos(0.05), 0.3 * np.sin(0.05), 0, 0, 0, 0.05]
    np.testing.assert_allclose(item["relative_pose"][1].numpy(), expected, atol=1e-6)
    # resize 24 x 40 -> 16 x 32 covers by 0.8: width 32, height round(19.2) = 19, 3 rows cut from the top
    k = item["intrinsics"][0, 0].numpy()
    sy = 19 / 24
    expected = [[16, 0, 19.5 * 0.8 - 0.1], [0, 20 * sy, 11.5 * sy + 0.5 * (sy - 1) - 3], [0, 0, 1]]
    np.testing.assert_allclose(k, expected, atol=1e-5)
    # backward flow at t = 1 points to the box centre at t = 0, SPEED behind: the block means
    # differ from -SPEED only by the offset of the block's voxels from the box centre
    labels = io.SequenceLabels(tmp_path, dataset.sequence_ids[0])
    np.testing.assert_allclose(item["flow"].numpy(), downsample_flow(labels.flow(1), GRID, 2))
    gmo = item["flow_mask"][1]
    mean_x = item["flow"][1, 0][gmo].mean().item() * 0.4
    assert abs(mean_x + SPEED) < 0.2


def test_empty_scene_and_full_resolution_labels(tmp_path):
    make_built_root(tmp_path, empty=True)
    item = OccupancyDataset(tmp_path, "train", 1, spec(), DataConfig(full_resolution_labels=True))[0]
    assert not item["labels"].any() and not item["flow"].any() and not item["flow_mask"].any()
    assert item["labels_full"].shape == (3,) + GRID.shape and item["labels_full"].dtype == torch.uint8


def test_loader_with_workers_matches_single_process(tmp_path):
    make_built_root(tmp_path, num_sequences=3)
    config = DataConfig(augment=False, batch_size=2, workers=2)
    dataset = OccupancyDataset(tmp_path, "train", 1, spec(), config, train=True)
    parallel = list(make_loader(dataset, config, shuffle=False))
    serial = [collate([dataset[0], dataset[1]]), collate([dataset[2]])]
    assert [b["sequence_id"] for b in parallel] == [b["sequence_id"] for b in serial]
    for a, b in zip(parallel, serial):
        for key in ("images", "intrinsics", "depth", "labels", "flow"):
            assert torch.equal(a[key], b[key]), key
    assert parallel[0]["images"].shape[0] == 2


def test_augmentation_changes_geometry_consistently(tmp_path):
    make_built_root(tmp_path)
    config = DataConfig(augment=True, resize_jitter=(0.2, 0.3))
    torch.manual_seed(0)
    item = OccupancyDataset(tmp_path, "train", 1, spec(), config, train=True)[0]
    plain = OccupancyDataset(tmp_path, "train", 1, spec(), config, train=False)[0]
    assert not torch.allclose(item["intrinsics"], plain["intrinsics"])
    # the same draw for a camera at every input frame
    assert torch.equal(item["intrinsics"][0], item["intrinsics"][1])
    assert torch.equal(item["labels"], plain["labels"])


def test_subset_and_errors(tmp_path):
    ids = [f"s{i:02d}" for i in range(13)]
    assert select_subset(ids, 1 / 6, "uniform") == ["s00", "s06", "s12"]
    assert select_subset(ids, 1 / 6, "first") == ["s00", "s01"]
    assert select_subset(ids, 1.0, "uniform") == ids
    make_built_root(tmp_path, num_sequences=6)
    subset = OccupancyDataset(tmp_path, "train", 1, spec(), DataConfig(subset_fraction=0.5), train=True)
    assert len(subset) == 3
    assert len(OccupancyDataset(tmp_path, "train", 1, spec(), DataConfig(subset_fraction=0.5))) == 6
    repeated = OccupancyDataset(tmp_path, "train", 1, spec(), DataConfig(repeat=2, max_sequences=2), train=True)
    assert repeated.sequence_ids == ["scene-0000_0000", "scene-0001_0000"] * 2
    with pytest.raises(DataError, match="Np=1"):
        OccupancyDataset(tmp_path, "train", 1, spec(num_past=2), DataConfig())
    with pytest.raises(DataError, match="fine-grained"):
        OccupancyDataset(tmp_path, "train", 2, spec(), DataConfig())
    dataset = OccupancyDataset(tmp_path, "train", 1, spec(), DataConfig())
    (tmp_path / "raw" / "samples" / "CAM_BACK" / f"{dataset.sequence_ids[0]}_1.png").unlink()
    with pytest.raises(DataError, match="CAM_BACK.*not found"):
        dataset[0]
    bad_cameras = InputSpec((16, 32), ("CAM_FRONT", "CAM_SIDE"), 1, 2, 2)
    with pytest.raises(DataError, match="CAM_SIDE"):
        OccupancyDataset(tmp_path, "train", 1, bad_cameras, DataConfig())[1]


def test_cache_keeps_deterministic_parts_and_augments_per_step(tmp_path, monkeypatch):
    make_built_root(tmp_path)
    config = DataConfig(augment=True, resize_jitter=(0.0, 0.3), cache=True)
    dataset = OccupancyDataset(tmp_path, "train", 1, spec(), config, train=True)
    torch.manual_seed(0)
    first = dataset[0]
    reads = []
    original = io.SequenceLabels
    monkeypatch.setattr(io, "SequenceLabels", lambda *a, **k: reads.append(a) or original(*a, **k))
    torch.manual_seed(1)
    second = dataset[0]
    assert reads == []  # targets came from the cache
    uncached = OccupancyDataset(tmp_path, "train", 1, spec(), DataConfig(augment=False), train=False)[0]
    for key in ("labels", "flow", "flow_mask"):
        assert torch.equal(first[key], second[key]) and torch.equal(first[key], uncached[key]), key
    assert not torch.equal(first["intrinsics"], second["intrinsics"])  # augmentation is still drawn per step
