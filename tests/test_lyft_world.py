"""A tiny world in the Lyft layout, loaded by the real LyftDataset, built and scored end to end.

The world is the hand-written nuScenes folder of test_sources_nuscenes (at 5 Hz) rewritten by
``cam4docc.synthetic.lyft.convert_to_lyft``: the same path ``cam4docc synth --format lyft`` takes.
"""

import json

import numpy as np
import pytest
from test_sources_nuscenes import VERSION, moving_car_scene, write_tiny_nuscenes

from cam4docc import io
from cam4docc.builder.config import BuildConfig
from cam4docc.builder.runner import run_build
from cam4docc.cli import main
from cam4docc.sources import lyft, open_source
from cam4docc.synthetic.lyft import LYFT_VERSION, convert_to_lyft

SMALL_GRID = {"lower": (-25.6, -25.6, -2.0), "upper": (25.6, 25.6, 2.0), "voxel_size": 0.4}


def _tiny_world(root, frames=(9, 8, 7)):
    """nuScenes folder at 5 Hz with a barrier (a class Lyft does not annotate) -> Lyft layout."""
    scenes = {}
    for i, count in enumerate(frames):
        scene = moving_car_scene(count)
        for frame in scene:
            frame["boxes"].append(("barrier1", "movable_object.barrier", (0.0, 6.0, 0.5), (0.5, 2.5, 1.0), 0.0, 4))
            frame["boxes"].append(("bus1", "vehicle.bus.rigid", (-8.0, 0.0, 1.5), (2.9, 11.0, 3.4), 0.0, 4))
        scenes[f"scene-{i:04d}"] = scene
    nuscenes_root = write_tiny_nuscenes(root / "nuscenes", scenes)
    table_dir = nuscenes_root / VERSION
    for table in ("sample", "sample_data", "ego_pose"):  # 2 Hz -> 5 Hz: 0.5 s steps become 0.2 s
        rows = json.loads((table_dir / f"{table}.json").read_text())
        for row in rows:
            row["timestamp"] = 1_000_000 + (row["timestamp"] - 1_000_000) * 2 // 5
        (table_dir / f"{table}.json").write_text(json.dumps(rows))
    return convert_to_lyft(nuscenes_root, VERSION, root / "lyft")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("lyftworld")
    info = _tiny_world(root)
    return root / "lyft", info


def test_the_real_sdk_loads_the_lyft_layout(world):
    from lyft_dataset_sdk.lyftdataset import LyftDataset

    out, info = world
    assert info.num_scenes == 3 and info.frame_interval == pytest.approx(0.2)
    assert info.dropped_annotations == 9 + 8 + 7  # the barrier of every frame
    sdk = LyftDataset(data_path=str(out), json_path=str(out / LYFT_VERSION), verbose=False)
    assert {c["name"] for c in sdk.category} == {"car", "pedestrian", "bus"}
    assert sdk.visibility == [] and all("visibility_token" not in a for a in sdk.sample_annotation)
    sample = sdk.sample[0]
    lidar_path = sdk.get_sample_data_path(sample["data"]["LIDAR_TOP"])
    assert lidar_path.parent.name == "lidar" and lidar_path.suffix == ".bin" and lidar_path.is_file()
    camera_path, boxes, intrinsic = sdk.get_sample_data(sample["data"]["CAM_FRONT"])
    assert camera_path.parent.name == "images" and camera_path.is_file() and intrinsic.shape == (3, 3)
    assert {sdk.get("sample_annotation", t)["category_name"] for t in sample["anns"]} == {"car", "pedestrian", "bus"}


def test_adapter_yields_records_at_5hz(world):
    out, _ = world
    source = lyft.LyftSource(out, LYFT_VERSION)
    assert source.json_path == out / LYFT_VERSION and source.options.visibility == "lidar_points"
    assert len(source.scene_names()) == 3
    assert source.scene_names("train") == ["scene-0000", "scene-0002"]  # round(3 * 130/180) = 2, seeded
    assert source.scene_names("val") == ["scene-0001"]
    scene = next(s for s in source.scene_records("val"))
    assert scene.name == "scene-0001" and scene.split == "val" and len(scene.frames) == 8
    assert np.diff([f.timestamp for f in scene.frames]).tolist() == [200_000] * 7
    frame = scene.frames[3]
    assert [c.channel for c in frame.cameras] == list(lyft.CAMERAS)
    np.testing.assert_allclose(frame.global_from_ego[:3, 3], [3.0, 0.0, 0.0])
    assert (out / frame.lidar_path).is_file() and all((out / c.path).is_file() for c in frame.cameras)
    assert sorted(b.category for b in frame.boxes) == ["bus", "car", "pedestrian"]
    assert {b.visibility for b in frame.boxes} == {4}  # 5 lidar points each
    car = next(b for b in frame.boxes if b.category == "car")
    np.testing.assert_allclose(car.translation, [11.0, 3.0, 0.5])


def test_visibility_rules_change_which_boxes_count(world):
    out, _ = world
    image = next(
        lyft.LyftSource(out, options=lyft.LyftOptions(visibility="image_fraction")).scene_records("val")
    ).frames[0]
    # the tiny cameras see 7 degrees each: the car beside the ego is in none of them, the bus
    # behind the ego is partly in CAM_BACK's view
    levels = {b.category: b.visibility for b in image.boxes}
    assert levels["car"] == 1 and levels["pedestrian"] == 1 and levels["bus"] >= 1
    assert {
        b.visibility
        for b in lyft.LyftSource(out, options=lyft.LyftOptions(visibility="none"))
        .scene_records("val")
        .__next__()
        .frames[0]
        .boxes
    } == {None}
    strict = lyft.LyftOptions(visibility="lidar_points", min_lidar_points=6)
    assert {b.visibility for b in next(lyft.LyftSource(out, options=strict).scene_records("val")).frames[0].boxes} == {
        1
    }


def test_wrong_frame_rate_is_an_error(world, tmp_path):
    out, _ = world
    with pytest.raises(lyft.LyftSourceError, match="0.200 s apart, not the expected 0.500 s"):
        next(lyft.LyftSource(out, options=lyft.LyftOptions(frame_interval=0.5)).scene_records())


def test_build_and_eval_give_5hz_horizons(world, tmp_path, capsys):
    out, _ = world
    source = open_source("lyft", out, LYFT_VERSION, options={"visibility": "lidar_points"})
    assert source.frame_interval == pytest.approx(0.2) and not source.has_occupancy
    config = BuildConfig()
    config.grid.lower, config.grid.upper, config.grid.voxel_size = SMALL_GRID.values()
    built = tmp_path / "built"
    summary = run_build(source, built, config, progress=False)
    assert summary["sequences"] == 3 + 2 + 1
    index = io.read_index(built)
    assert (index.source, index.frame_interval, index.has_fine) == ("lyft", 0.2, False)
    assert index.options["splits"] == {"train": ["scene-0000", "scene-0002"], "val": ["scene-0001"]}
    assert index.options["source_options"]["visibility"] == "lidar_points"
    sequences = io.list_sequences(built)
    meta = io.read_meta(built, sequences[0])
    assert sorted(i.gmo_class for i in meta.instances) == ["bus", "car", "pedestrian"]
    # perfect forecasts: the ground truth itself
    pred = tmp_path / "pred"
    for sequence_id in sequences:
        io.write_prediction(pred, sequence_id, io.read_labels(built, sequence_id, 1))
    result_path = tmp_path / "eval.json"
    assert main(["eval", "--data", str(built), "--pred", str(pred), "--task", "1", "--json", str(result_path),
                 "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "IoU_f (0.8 s)" in printed
    assert all(f"{h} s" in printed for h in ("0.2", "0.4", "0.6", "0.8"))
    result = json.loads(result_path.read_text())
    assert result["horizons_s"] == [0.2, 0.4, 0.6, 0.8]
    assert result["IoU_c"]["GMO"] == pytest.approx(100.0) and result["IoU_f"]["GMO"] == pytest.approx(100.0)


def test_build_cli_passes_lyft_options(world, tmp_path, capsys):
    out, _ = world
    built = tmp_path / "built"
    grid = [f"build.grid.{k}={list(v) if isinstance(v, tuple) else v}" for k, v in SMALL_GRID.items()]
    code = main(["build", "--source", "lyft", "--dataroot", str(out), "--version", LYFT_VERSION, "--out", str(built),
                 "--no-progress", "lyft.visibility=none", *grid])
    assert code == 0, capsys.readouterr().err
    assert io.read_index(built).options["source_options"]["visibility"] == "none"
    assert main(["build", "--source", "lyft", "--dataroot", str(out), "--version", LYFT_VERSION, "--out",
                 str(tmp_path / "x"), "lyft.visibility=camera"]) == 2
    assert "visibility" in capsys.readouterr().err
    assert main(["build", "--source", "nuscenes", "--dataroot", str(out), "--version", LYFT_VERSION, "--out",
                 str(tmp_path / "y"), "nuscenes.foo=1"]) == 2
    assert "takes no options" in capsys.readouterr().err


def test_lidar_rule_needs_point_counts(world, tmp_path):
    import shutil

    out, _ = world
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    table = copy / LYFT_VERSION / "sample_annotation.json"
    rows = json.loads(table.read_text())
    del rows[3]["num_lidar_pts"]
    table.write_text(json.dumps(rows))
    with pytest.raises(lyft.LyftSourceError, match=f"{rows[3]['token']} has no num_lidar_pts"):
        list(lyft.LyftSource(copy).scene_records())
    assert len(list(lyft.LyftSource(copy, options=lyft.LyftOptions(visibility="none")).scene_records())) == 3
