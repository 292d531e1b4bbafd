"""The synthetic world in the nuScenes v1.0 format: the real devkit loads it, tables are
consistent, the split file exists, the CLI refuses bad input, output is deterministic."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud

from cam4docc.cli import main
from cam4docc.synthetic import generate
from cam4docc.synthetic.catalog import GMO_KINDS, KINDS
from cam4docc.synthetic.nuscenes_format import TABLES, occupancy_path
from cam4docc.synthetic.sensors import CAMERA_CHANNELS

CHANNELS = set(CAMERA_CHANNELS) | {"LIDAR_TOP"}


@pytest.fixture(scope="module")
def nusc(mini_world):
    return NuScenes(version=mini_world.version, dataroot=str(mini_world.dataroot), verbose=False)


def test_devkit_loads_all_tables_and_links(nusc, mini_world):
    for table in TABLES:
        assert (mini_world.dataroot / mini_world.version / f"{table}.json").is_file()
    assert [scene["name"] for scene in nusc.scene] == mini_world.scene_names
    splits = json.loads((mini_world.dataroot / mini_world.version / "splits.json").read_text())
    assert splits == mini_world.splits and set(splits["train"]) | set(splits["val"]) == set(mini_world.scene_names)
    assert not set(splits["train"]) & set(splits["val"])
    for scene in nusc.scene:
        samples, token = [], scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            samples.append(sample)
            token = sample["next"]
        assert len(samples) == scene["nbr_samples"] == 8 and samples[-1]["token"] == scene["last_sample_token"]
        times = np.array([s["timestamp"] for s in samples])
        assert np.all(np.abs(np.diff(times) - 500_000) < 10_000)  # 2 Hz key frames
        for sample in samples:
            assert set(sample["data"]) == CHANNELS
            lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            assert lidar["timestamp"] == sample["timestamp"]
            ego_tokens = set()
            for _channel, data_token in sample["data"].items():
                data = nusc.get("sample_data", data_token)
                assert abs(data["timestamp"] - lidar["timestamp"]) <= 40_000
                ego = nusc.get("ego_pose", data["ego_pose_token"])
                assert ego["timestamp"] == data["timestamp"] and ego["translation"][2] == 0.0
                ego_tokens.add(data["ego_pose_token"])
                assert (mini_world.dataroot / data["filename"]).is_file()
                if data["prev"]:
                    assert nusc.get("sample_data", data["prev"])["next"] == data_token
            assert len(ego_tokens) == 7
            assert (mini_world.dataroot / occupancy_path(scene["token"], lidar["token"])).is_file()
    for log in nusc.log:
        assert (mini_world.dataroot / nusc.get("map", log["map_token"])["filename"]).is_file()


def test_sensor_calibration_is_nuscenes_like(nusc):
    sample = nusc.sample[0]
    for channel, data_token in sample["data"].items():
        data = nusc.get("sample_data", data_token)
        calib = nusc.get("calibrated_sensor", data["calibrated_sensor_token"])
        if channel == "LIDAR_TOP":
            assert calib["camera_intrinsic"] == [] and calib["translation"] == pytest.approx(
                [0.9437, 0, 1.8402], abs=1e-3
            )
            points = LidarPointCloud.from_file(str(Path(nusc.dataroot) / data["filename"]))
            raw = np.fromfile(Path(nusc.dataroot) / data["filename"], dtype=np.float32).reshape(-1, 5)
            assert points.points.shape[0] == 4 and points.nbr_points() == len(raw) > 1000
            assert set(np.unique(raw[:, 4]).astype(int)) <= set(range(32)) and raw[:, 3].max() <= 255
        else:
            intrinsic = np.array(calib["camera_intrinsic"])
            assert data["width"] == 160 and data["height"] == 90
            assert intrinsic[0, 0] == pytest.approx(1266.4 * 160 / 1600, rel=0.05) or channel == "CAM_BACK"
            assert calib["translation"][2] == pytest.approx(1.5, abs=0.1)


def test_annotations_cover_all_gmo_categories_with_gaps(nusc):
    categories = {nusc.get("category", inst["category_token"])["name"] for inst in nusc.instance}
    assert {KINDS[kind].category for kind in GMO_KINDS} <= categories
    assert {"vehicle.bus.rigid", "human.pedestrian.adult", "vehicle.construction", "vehicle.trailer"} <= categories
    sample_index = {sample["token"]: i for i, sample in enumerate(nusc.sample)}
    gaps = 0
    for instance in nusc.instance:
        annotations, token = [], instance["first_annotation_token"]
        while token:
            annotations.append(nusc.get("sample_annotation", token))
            token = annotations[-1]["next"]
        assert len(annotations) == instance["nbr_annotations"]
        assert annotations[-1]["token"] == instance["last_annotation_token"]
        frames = [sample_index[a["sample_token"]] for a in annotations]
        assert frames == sorted(frames)
        gaps += frames[-1] - frames[0] + 1 > len(frames)
    assert gaps >= 1
    visibilities = {a["visibility_token"] for a in nusc.sample_annotation}
    assert visibilities <= {"1", "2", "3", "4"} and {"1", "4"} <= visibilities
    for annotation in nusc.sample_annotation:
        assert len(annotation["size"]) == 3 and np.linalg.norm(annotation["rotation"]) == pytest.approx(1.0)
        assert annotation["num_lidar_pts"] >= 0


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.md5(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "synth_result.json"}


def test_deterministic_for_a_seed(tmp_path):
    options = dict(num_scenes=1, frames_per_scene=2, image_size=(18, 32), lidar_azimuth_steps=64, progress=False)
    generate(tmp_path / "a", seed=3, **options)
    generate(tmp_path / "b", seed=3, **options)
    generate(tmp_path / "c", seed=4, **options)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    assert _digest(tmp_path / "a") != _digest(tmp_path / "c")
    assert "SYNTHETIC" in (tmp_path / "a" / "README").read_text()


def test_cli_refuses_non_empty_directory_and_bad_parameters(tmp_path, capsys):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "keep.txt").write_text("mine")
    assert main(["synth", "--out", str(tmp_path / "busy"), "--scenes", "1", "--frames", "1"]) == 2
    assert "not empty" in capsys.readouterr().err
    for bad in (["--scenes", "0"], ["--frames", "0"], ["--image-size", "4", "4"], ["world.nonsense=1"],
                ["world.gap_fraction=2"], ["--seed", "-3"], ["world.frames_per_scene=abc"]):
        assert main(["synth", "--out", str(tmp_path / "new")] + bad) == 2
        error = capsys.readouterr().err
        assert error.startswith("cam4docc synth: error:") and "Traceback" not in error and len(error.splitlines()) == 1
        assert not (tmp_path / "new").exists()
    args = ["synth", "--out", str(tmp_path / "busy"), "--scenes", "1", "--frames", "1", "--image-size", "18", "32",
            "world.lidar_azimuth_steps=64", "--overwrite"]
    assert main(args) == 0
    assert (tmp_path / "busy" / "keep.txt").read_text() == "mine"  # only our own outputs are replaced
    assert json.loads((tmp_path / "busy" / "synth_result.json").read_text())["key_frames"] == 1


def test_parallel_generation_is_identical(tmp_path):
    options = dict(num_scenes=2, frames_per_scene=1, image_size=(18, 32), lidar_azimuth_steps=64, progress=False)
    generate(tmp_path / "serial", seed=5, workers=1, **options)
    generate(tmp_path / "parallel", seed=5, workers=2, **options)
    assert _digest(tmp_path / "serial") == _digest(tmp_path / "parallel")


def test_cli_reports_an_unusable_output_path_in_one_line(tmp_path, capsys):
    (tmp_path / "a_file").write_text("")
    for out in (tmp_path / "a_file", tmp_path / "a_file" / "below"):
        assert main(["synth", "--out", str(out), "--scenes", "1", "--frames", "1"]) == 2
        error = capsys.readouterr().err
        assert error.startswith("cam4docc synth: error:") and len(error.splitlines()) == 1


def test_annotate_unseen_false_keeps_only_objects_a_sensor_saw(tmp_path):
    options = dict(num_scenes=1, frames_per_scene=3, image_size=(45, 80), lidar_azimuth_steps=128, gap_fraction=0.0,
                   progress=False)
    every = generate(tmp_path / "every", seed=2, **options)
    seen = generate(tmp_path / "seen", seed=2, annotate_unseen=False, **options)
    all_annotations = json.loads((every.dataroot / every.version / "sample_annotation.json").read_text())
    kept = json.loads((seen.dataroot / seen.version / "sample_annotation.json").read_text())
    unseen = [a for a in all_annotations if a["num_lidar_pts"] == 0 and a["visibility_token"] == "1"]
    assert unseen and len(kept) < len(all_annotations)
    assert {a["token"] for a in kept} >= {a["token"] for a in all_annotations if a["num_lidar_pts"] > 0}
    NuScenes(version=seen.version, dataroot=str(seen.dataroot), verbose=False)  # links still consistent
