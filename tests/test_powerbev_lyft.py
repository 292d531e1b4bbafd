"""PowerBEV-3D on Lyft: each built frame carries its log's LiDAR calibration (``FrameMeta.
ego_from_lidar``), the batch passes it on and PowerBEV's network and lifting use it; the Lyft
split file takes indices into the scene table, so PowerBEV's own ``lyft_splits.py`` lists (read
from its mirror at test time, never copied) choose PowerBEV's scenes."""

from __future__ import annotations

import ast
import json

import numpy as np
import pytest
import torch
from test_lyft_world import SMALL_GRID, _tiny_world

from cam4docc import geometry, io
from cam4docc.builder.config import BuildConfig
from cam4docc.builder.runner import run_build
from cam4docc.sources import lyft, open_source
from cam4docc.synthetic.lyft import LYFT_VERSION


# --------------------------------------------------------------------------- the split
def test_split_file_takes_indices_into_the_scene_table(tmp_path):
    table = ["host-b", "host-c", "host-a", "host-d"]  # table order, not sorted
    path = tmp_path / "split.json"
    path.write_text(json.dumps({"train": [0, 2], "val": ["host-c"]}))
    assert lyft.split_scenes(table, path) == {"host-b": "train", "host-a": "train", "host-c": "val"}
    path.write_text(json.dumps({"train": [4]}))
    with pytest.raises(lyft.LyftSourceError, match="index 4 is out of range: the scene table has 4 scenes"):
        lyft.split_scenes(table, path)
    path.write_text(json.dumps({"train": [True]}))
    with pytest.raises(lyft.LyftSourceError, match="neither a scene name nor an integer index"):
        lyft.split_scenes(table, path)
    path.write_text(json.dumps({"train": [0], "val": ["host-b"]}))
    with pytest.raises(lyft.LyftSourceError, match="in both train and val"):
        lyft.split_scenes(table, path)


def powerbev_lyft_indices() -> dict[str, list[int]]:
    """``TRAIN_LYFT_INDICES`` / ``VAL_LYFT_INDICES`` of PowerBEV's ``powerbev/utils/lyft_splits.py``
    (its mirror, parsed with ``ast``: nothing of it runs or is copied)."""
    from reference.model_harness import GitTree, mirrors_root
    from reference.powerbev_harness import POWERBEV

    root = mirrors_root()
    if root is None or not (root / POWERBEV / "repo").exists():
        pytest.skip(f"set CAM4DOCC_MIRRORS to a folder with {POWERBEV}/repo")
    source = GitTree(root / POWERBEV / "repo").read("powerbev/utils/lyft_splits.py")
    values = {node.targets[0].id: ast.literal_eval(node.value) for node in ast.parse(source).body
              if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name)}
    return {"train": values["TRAIN_LYFT_INDICES"], "val": values["VAL_LYFT_INDICES"]}


def test_powerbevs_split_file_chooses_powerbevs_scenes(tmp_path):
    indices = powerbev_lyft_indices()
    assert not set(indices["train"]) & set(indices["val"])
    count = max(indices["train"] + indices["val"]) + 1
    rng = np.random.default_rng(0)
    table = [f"host-{rng.integers(1 << 30):x}-scene" for _ in range(count)]  # a scene table in no sorted order
    path = tmp_path / "powerbev_lyft_split.json"
    path.write_text(json.dumps(indices))
    chosen = lyft.split_scenes(table, path)
    for split in ("train", "val"):  # PowerBEV's get_scenes: [scenes[i] for i in indices], scenes in table order
        assert sorted(n for n, s in chosen.items() if s == split) == sorted(table[i] for i in indices[split])


# --------------------------------------------------------------------------- the calibration
def lidar_calibration(scene: int) -> np.ndarray:
    """A LiDAR calibration of its own per scene (log), none of them nuScenes'."""
    return geometry.make_transform(geometry.yaw_to_matrix(np.deg2rad(2.0 * scene)),
                                   (1.1 + 0.3 * scene, 0.1 * scene, 1.6 + 0.2 * scene))


@pytest.fixture(scope="module")
def lyft_root(tmp_path_factory):
    """The tiny Lyft world with one LIDAR_TOP calibration per scene, built (task 1)."""
    root = tmp_path_factory.mktemp("lyft_calibration")
    _tiny_world(root)
    tables = root / "lyft" / LYFT_VERSION
    read = {name: json.loads((tables / f"{name}.json").read_text())
            for name in ("calibrated_sensor", "sample_data", "sample", "scene")}
    scene_of_sample = {s["token"]: s["scene_token"] for s in read["sample"]}
    scene_number = {s["token"]: int(s["name"].split("-")[1]) for s in read["scene"]}
    lidar = next(c for c in read["calibrated_sensor"] if c["token"] == "cs-LIDAR_TOP")
    for number in sorted(set(scene_number.values())):
        pose = lidar_calibration(number)
        rotation = geometry.matrices_to_quaternions(pose[None, :3, :3])[0].tolist()
        read["calibrated_sensor"].append({**lidar, "token": f"cs-LIDAR_TOP-{number}",
                                          "translation": pose[:3, 3].tolist(), "rotation": rotation})
    for record in read["sample_data"]:
        if record["calibrated_sensor_token"] == "cs-LIDAR_TOP":
            record["calibrated_sensor_token"] = f"cs-LIDAR_TOP-{scene_number[scene_of_sample[record['sample_token']]]}"
    for name in ("calibrated_sensor", "sample_data"):
        (tables / f"{name}.json").write_text(json.dumps(read[name]))
    config = BuildConfig()
    config.grid.lower, config.grid.upper, config.grid.voxel_size = SMALL_GRID.values()
    source = open_source("lyft", root / "lyft", LYFT_VERSION, options={"visibility": "none"})
    run_build(source, root / "built", config, progress=False)
    return root / "built"


def test_lyft_frames_carry_their_logs_calibration(lyft_root):
    for sequence_id in io.list_sequences(lyft_root):
        meta = io.read_meta(lyft_root, sequence_id)
        expected = lidar_calibration(int(meta.scene_name.split("-")[1]))
        for frame in meta.frames:
            np.testing.assert_allclose(frame.ego_from_lidar, expected, atol=1e-6)


def test_powerbev3d_lifts_with_the_samples_calibration(lyft_root):
    from test_powerbev_net import tiny

    from cam4docc.data import OccupancyDataset, collate
    from cam4docc.models.baselines.powerbev_lifting import lift_forecast
    from cam4docc.models.baselines.powerbev_net import PowerBEVNet, ego_from_lidar

    grid = [f"model.grid.{k}={list(v) if isinstance(v, tuple) else v}" for k, v in SMALL_GRID.items()]
    config = tiny(*grid, "model.voxel_factor=2")
    dataset = OccupancyDataset(lyft_root, "val", 1, config.input_spec(), config.data)
    sample = dataset[0]
    scene = int(io.read_meta(lyft_root, sample["sequence_id"]).scene_name.split("-")[1])
    assert scene == 1 and sample["ego_from_lidar"].shape == (3, 4, 4)
    torch.testing.assert_close(sample["ego_from_lidar"][-1], torch.from_numpy(lidar_calibration(1)).float())
    model = PowerBEVNet(config.model).eval()
    with torch.no_grad():
        outputs = model(collate([sample]))
    torch.testing.assert_close(outputs["ego_from_lidar"][0], sample["ego_from_lidar"][-1])
    # a car ahead in every frame: its lifted voxels follow the sample's calibration, not model.powerbev.lidar_in_ego
    segmentation = torch.zeros(1, 6, 2, 64, 64)
    segmentation[:, :, 0] = 3.0
    segmentation[:, :, 1, 33:36, 30:33] = 8.0
    segmentation[:, :, 1, 34, 31] = 9.0
    outputs.update(bev_segmentation=segmentation, bev_flow=torch.zeros(1, 6, 2, 64, 64))
    full = geometry.VoxelGrid.from_config(config.model.grid)
    forecast = model.sparse_forecast(outputs, 0, full)
    instances = model.bev_instances(outputs, 0)
    for calibration, same in ((lidar_calibration(1), True), (ego_from_lidar(config.model), False)):
        lifted = lift_forecast(instances, outputs["bev_flow"][0], np.linalg.inv(calibration), full, config.model)
        equal = all(np.array_equal(forecast.frame(t)[0], frame["flat"]) for t, frame in enumerate(lifted))
        assert equal == same
    assert len(forecast.frame(0)[0]) > 0
    # its validation logits too: the model-grid lookup of the sample's calibration
    assert not torch.equal(model.model_grid_lookup(outputs["ego_from_lidar"][0])[1], model.model_grid_inside)


def test_a_root_built_before_the_calibration_was_stored_falls_back_to_the_config(lyft_root, tmp_path):
    import shutil

    from test_powerbev_net import tiny

    from cam4docc.data import OccupancyDataset, collate
    from cam4docc.models.baselines.powerbev_net import PowerBEVNet, ego_from_lidar

    old = tmp_path / "old"
    shutil.copytree(lyft_root, old)
    for path in old.glob("*/*.json"):
        meta = json.loads(path.read_text())
        for frame in meta["frames"]:
            del frame["ego_from_lidar"]
        path.write_text(json.dumps(meta))
    assert io.read_meta(old, io.list_sequences(old)[0]).frames[0].ego_from_lidar is None
    grid = [f"model.grid.{k}={list(v) if isinstance(v, tuple) else v}" for k, v in SMALL_GRID.items()]
    config = tiny(*grid, "model.voxel_factor=2")
    sample = OccupancyDataset(old, "val", 1, config.input_spec(), config.data)[0]
    assert "ego_from_lidar" not in sample
    with torch.no_grad():
        outputs = PowerBEVNet(config.model).eval()(collate([sample]))
    torch.testing.assert_close(outputs["ego_from_lidar"][0], torch.from_numpy(ego_from_lidar(config.model)).float())
