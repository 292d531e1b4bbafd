"""The build run end to end on a tiny nuScenes folder: read-back, resume, shards, bad input, CLI."""

import json

import numpy as np
import pytest
from test_sources_nuscenes import VERSION, moving_car_scene, write_tiny_nuscenes

from cam4docc import geometry, io
from cam4docc.builder.config import BuildConfig
from cam4docc.builder.runner import BuildError, run_build
from cam4docc.cli import main
from cam4docc.sources.nuscenes import NuScenesSource
from cam4docc.tasks import TASKS


@pytest.fixture()
def tiny(tmp_path):
    root = tmp_path / "nuscenes"
    write_tiny_nuscenes(root, {"scene-0001": moving_car_scene(8), "scene-0002": moving_car_scene(5),
                               "scene-0003": moving_car_scene(7)}, occ_root=root / "occ",
                        splits={"train": ["scene-0001", "scene-0002"], "val": ["scene-0003"]})
    return root


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and not p.name.startswith("build_summary")}


def test_build_and_read_back(tiny, tmp_path):
    out = tmp_path / "out"
    summary = run_build(NuScenesSource(tiny, VERSION, tiny / "occ"), out, BuildConfig(), workers=2, progress=False)
    assert io.list_sequences(out, "train") == ["scene-0001_0002", "scene-0001_0003"]
    assert io.list_sequences(out, "val") == ["scene-0003_0002"]
    assert summary["sequences_written"] == 3 and summary["sequences_skipped"] == 0
    assert summary["skipped"] == [{"scene": "scene-0002", "sequences": 0, "reason": "only 5 key frames"}]
    assert summary["dropped_instances"] == {"low_visibility_newcomer": 3}  # the pedestrian, seen at < 40 %
    assert summary["instances_per_class"] == {"car": 3}
    assert json.loads((out / "build_summary.json").read_text())["instances"] == 3
    assert (out / "build_config.yaml").is_file()
    index = io.read_index(out)
    assert (index.source, index.version, index.num_past, index.num_future, index.has_fine) == (
        "nuscenes", VERSION, 2, 4, True)
    assert index.options["splits"] == {"train": ["scene-0001", "scene-0002"], "val": ["scene-0003"]}

    meta = io.read_meta(out, "scene-0001_0003")
    assert [f.t for f in meta.frames] == list(range(-2, 5)) and len(meta.frames[0].cameras) == 6
    present = meta.frames[2]
    assert present.sample_token == "scene-0001-s3"
    np.testing.assert_allclose(present.present_from_lidar, np.eye(4), atol=1e-12)
    # the car is at global (11, 3) at key frame 3; the present LiDAR is at (3.9, 0) turned by -90 deg
    (car,) = meta.instances
    np.testing.assert_allclose(
        io.SequenceLabels(out, "scene-0001_0003").centres[2, car.id], [-3.0, 7.1, -1.3], atol=1e-5
    )
    assert car.boxes[2]["t"] == 0 and car.boxes[2]["centre"] == pytest.approx([-3.0, 7.1, -1.3])
    # a camera of frame t = 1 (key frame 4): LIDAR <- camera through that camera's own ego pose
    camera = meta.frames[3].cameras[1]
    global_from_lidar = np.asarray(meta.frames[3].global_from_lidar)
    ego = geometry.make_transform(np.eye(3), [4.0 + 0.2, 0.0, 0.0])
    expected = geometry.invert_transform(global_from_lidar) @ ego @ np.asarray(_calibration(tiny, "CAM_FRONT_RIGHT"))
    np.testing.assert_allclose(camera.lidar_from_camera, expected, atol=1e-6)  # stored to 1e-6
    assert camera.channel == "CAM_FRONT_RIGHT" and (tiny / camera.path).is_file()

    labels = {task: io.read_labels(out, "scene-0001_0003", task) for task in TASKS}
    car_voxel = tuple(io.SequenceLabels(out, "scene-0001_0003").index.grid.point_to_index(
        np.array([[-3.0, 7.1, -1.3]]))[0])
    for task in TASKS:
        assert labels[task][0][car_voxel] == io.GMO
    assert (labels[4] == io.GSO).sum() == 5  # the road voxel under the ego, once per output frame
    flows = io.read_flow(out, "scene-0001_0003")
    assert len(flows) == 5 and all(len(f) for _, f in flows)


def _calibration(root, channel):
    rows = json.loads((root / VERSION / "calibrated_sensor.json").read_text())
    row = next(r for r in rows if r["token"] == f"cs-{channel}")
    return geometry.make_transform(row["rotation"], row["translation"])


def test_resume_and_shards_give_identical_files(tiny, tmp_path):
    source = NuScenesSource(tiny, VERSION)
    full = tmp_path / "full"
    run_build(source, full, BuildConfig(), progress=False)
    reference = _files(full)
    # a build killed after some sequences: remove one finished sequence and rebuild
    (full / "train" / "scene-0001_0003.json").unlink()
    summary = run_build(source, full, BuildConfig(), progress=False)
    assert summary["sequences_written"] == 1 and summary["sequences_existing"] == 2
    assert _files(full) == reference
    shards = tmp_path / "shards"
    parts = [run_build(source, shards, BuildConfig(), shard=(i, 2), progress=False) for i in range(2)]
    assert sorted(p["sequences_written"] for p in parts) == [0, 3]  # scenes 0001, 0003 | 0002 (too short)
    assert (shards / "build_summary_shard1of2.json").is_file()
    assert _files(shards) == reference
    with pytest.raises(BuildError, match="different"):
        run_build(source, full, BuildConfig(range_rule="frame"), progress=False)


def test_shards_built_apart_are_one_build_byte_for_byte(tiny, tmp_path):
    """A SLURM array: shard i of 3 on its own machine and folder, fine labels included; the
    union of the shards' files (summaries aside) is the one-machine build, byte for byte."""
    source = NuScenesSource(tiny, VERSION, tiny / "occ")
    run_build(source, tmp_path / "one", BuildConfig(), workers=2, progress=False)
    reference = _files(tmp_path / "one")
    assert any("/frames/" in name for name in reference)  # the fine labels' key frames
    union: dict[str, bytes] = {}
    for i in range(3):
        run_build(source, tmp_path / f"shard{i}", BuildConfig(), shard=(i, 3), progress=False)
        for name, data in _files(tmp_path / f"shard{i}").items():
            assert union.setdefault(name, data) == data  # shared files (index.json, config) agree
    assert union == reference
    # files lost: a sequence, and (apart) a key frame that only finished sequences link to; a rerun restores them
    for lost in (next(name for name in reference if name.endswith(".json") and name.count("/") == 1),
                 next(name for name in reference if "/frames/" in name)):
        (tmp_path / "one" / lost).unlink()
        run_build(source, tmp_path / "one", BuildConfig(), progress=False)
        assert _files(tmp_path / "one") == reference


def test_missing_camera_and_occupancy_files(tiny, tmp_path):
    (tiny / "samples" / "CAM_BACK" / "scene-0001-s7.jpg").unlink()
    (tiny / "occ" / "scene_tok-scene-0003" / "occupancy" / "scene-0003-s4-LIDAR_TOP.npy").write_bytes(b"junk")
    with pytest.raises(BuildError, match="scene-0001-s7.jpg"):
        run_build(NuScenesSource(tiny, VERSION), tmp_path / "a", BuildConfig(), workers=2, progress=False)
    out = tmp_path / "b"
    summary = run_build(NuScenesSource(tiny, VERSION, tiny / "occ"), out, BuildConfig(), skip_bad=True, progress=False)
    reasons = {item["ids"][0]: item["reason"] for item in summary["skipped"] if "ids" in item}
    assert set(reasons) == {"scene-0001_0003", "scene-0003_0002"}
    assert "missing file" in reasons["scene-0001_0003"] and "scene-0003-s4-LIDAR_TOP.npy" in reasons["scene-0003_0002"]
    assert io.list_sequences(out) == ["scene-0001_0002"]
    assert not list(out.rglob("*.tmp")) and not (out / "train" / "scene-0001_0003.npz").exists()


def test_cli_build_and_one_line_errors(tiny, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["build", "--dataroot", str(tiny), "--version", VERSION, "--out", str(out), "--no-progress",
                 "build.box_mode=hull", "--shard", "0/1"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[0])["sequences_written"] == 3
    assert io.read_index(out).options["box_mode"] == "hull"
    assert main(["build", "--dataroot", str(tmp_path / "none"), "--version", VERSION, "--out", str(out)]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert main(["build", "--dataroot", str(tiny), "--version", VERSION, "--out", str(out), "--shard", "3/2"]) == 2
    assert main(["build", "--dataroot", str(tiny), "--version", VERSION, "--out", str(out),
                 "build.range_rule=sometimes"]) == 2
    assert "range_rule" in capsys.readouterr().err
