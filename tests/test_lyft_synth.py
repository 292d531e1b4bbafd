"""``cam4docc synth --format lyft`` -> the real LyftDataset -> ``cam4docc build --source lyft`` ->
``cam4docc eval``: the synthetic world in the Lyft layout, end to end through the CLI."""

import json

import numpy as np
import pytest

from cam4docc import io
from cam4docc.cli import main
from cam4docc.sources import lyft
from cam4docc.synthetic.lyft import LYFT_VERSION

SMALL = ["--scenes", "2", "--frames", "8", "--image-size", "45", "80", "world.lidar_azimuth_steps=256",
         "world.num_lane_agents=6", "world.num_parked=4", "world.num_pedestrians=4",
         "world.num_cross_agents=1", "world.static_density=0.3"]
#: a 128 x 128 x 10 label grid of 0.4 m keeps the dense ground-truth "forecasts" small
GRID = ["build.grid.lower=[-25.6, -25.6, -2.0]", "build.grid.upper=[25.6, 25.6, 2.0]",
        "build.grid.voxel_size=0.4"]


@pytest.fixture(scope="module")
def lyft_world(tmp_path_factory):
    out = tmp_path_factory.mktemp("lyft_synth") / "world"
    assert main(["synth", "--format", "lyft", "--out", str(out), *SMALL]) == 0
    return out


@pytest.fixture(scope="module")
def lyft_built(lyft_world, tmp_path_factory):
    built = tmp_path_factory.mktemp("lyft_built") / "built"
    assert main(["build", "--source", "lyft", "--dataroot", str(lyft_world), "--version", LYFT_VERSION,
                 "--out", str(built), "--no-progress", *GRID]) == 0
    return built


def test_synth_writes_what_the_sdk_loads(lyft_world):
    from lyft_dataset_sdk.lyftdataset import LyftDataset

    sdk = LyftDataset(data_path=str(lyft_world), json_path=str(lyft_world / LYFT_VERSION), verbose=False)
    assert len(sdk.scene) == 2 and len(sdk.sample) == 16
    assert {c["name"] for c in sdk.category} <= set(lyft.CATEGORIES)
    assert {"car", "pedestrian", "other_vehicle"} <= {a["category_name"] for a in sdk.sample_annotation}
    for scene in sdk.scene:  # 5 Hz key frames, give or take the writer's few ms of jitter
        stamps, token = [], scene["first_sample_token"]
        while token:
            stamps.append(sdk.get("sample", token)["timestamp"])
            token = sdk.get("sample", token)["next"]
        assert len(stamps) == 8 and np.allclose(np.diff(stamps) * 1e-6, 0.2, atol=0.01)
    sample = sdk.sample[0]
    for channel in ("LIDAR_TOP", *lyft.CAMERAS):
        assert sdk.get_sample_data_path(sample["data"][channel]).is_file()
    points = np.fromfile(sdk.get_sample_data_path(sample["data"]["LIDAR_TOP"]), np.float32).reshape(-1, 5)
    assert len(points) > 100 and np.isfinite(points).all()
    result = json.loads((lyft_world / "synth_result.json").read_text())
    assert (
        result["scenes"] == 2
        and result["key_frames"] == 16
        and result["frame_interval"] == pytest.approx(0.2, abs=0.01)
    )
    # a second write into the same folder needs --overwrite
    assert main(["synth", "--format", "lyft", "--out", str(lyft_world), *SMALL]) == 2


def test_build_writes_a_5hz_task1_root(lyft_built):
    index = io.read_index(lyft_built)
    assert (index.source, index.frame_interval, index.has_fine, index.version) == ("lyft", 0.2, False, LYFT_VERSION)
    assert index.options["source_options"]["visibility"] == "lidar_points"
    assert sorted(sum(index.options["splits"].values(), [])) == ["scene-0001", "scene-0002"]
    sequences = io.list_sequences(lyft_built)
    assert len(sequences) == 2 * (8 - 6)
    classes = {i.gmo_class for s in sequences for i in io.read_meta(lyft_built, s).instances}
    assert "car" in classes and "truck" in classes  # other_vehicle (trailers, construction) -> truck
    with pytest.raises(io.LabelFormatError, match="fine-grained"):
        io.read_labels(lyft_built, sequences[0], 2)


def test_eval_reports_the_lyft_horizons(lyft_built, tmp_path, capsys):
    pred = tmp_path / "pred"
    for sequence_id in io.list_sequences(lyft_built):
        io.write_prediction(pred, sequence_id, io.read_labels(lyft_built, sequence_id, 1),
                            instances=io.read_instances(lyft_built, sequence_id, 1))
    out = tmp_path / "eval.json"
    capsys.readouterr()
    assert main(["eval", "--data", str(lyft_built), "--pred", str(pred), "--task", "1", "--vpq",
                 "--json", str(out), "--no-progress"]) == 0
    table = capsys.readouterr().out
    assert "IoU_f (0.8 s)" in table and "0.2 s" in table and "0.6 s" in table
    result = json.loads(out.read_text())
    assert result["horizons_s"] == [0.2, 0.4, 0.6, 0.8]
    assert result["dataset"]["source"] == "lyft"
    assert result["IoU_f"]["GMO"] == pytest.approx(100.0) and result["VPQ"] == pytest.approx(100.0)
    assert all(v == pytest.approx(100.0) for v in result["IoU_per_step"]["GMO"])
