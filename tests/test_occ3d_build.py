"""The Occ3D protocol end to end on a synthetic world: build (windows, frames, resume), the
reference forecasts, ``cam4docc eval --protocol occ3d``, and OccWorld's metric on the same forecasts."""

from __future__ import annotations

import json

import numpy as np
import pytest
from occ3d_world import FRAMES, make_occ3d_world
from reference import occworld_harness

from cam4docc import occ3d
from cam4docc.builder.occ3d_build import Occ3DBuildConfig, run_occ3d_build, window_starts
from cam4docc.cli import main
from cam4docc.engine.eval_occ3d import evaluate_occ3d
from cam4docc.io.occ3d import Occ3DFormatError, frame_path
from cam4docc.io.occ3d_root import Occ3DRoot
from cam4docc.models.baselines.occ3d_references import reference_forecast
from cam4docc.sources.occ3d import open_occ3d


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_occ3d_world(tmp_path_factory.mktemp("occ3d_build_world"))


@pytest.fixture(scope="module")
def built(world, tmp_path_factory):
    out = tmp_path_factory.mktemp("occ3d_built")
    source = open_occ3d(world.dataroot, world.version)
    run_occ3d_build(source, out, Occ3DBuildConfig(windows="all"), progress=False)
    return Occ3DRoot(out)


def test_window_counts_follow_occworld_or_all():
    # OccWorld's loader: L - (Np + Nf + 1) windows of a scene (28 of 40 frames); all: L - (Np + Nf) + 1
    assert len(window_starts(40, Occ3DBuildConfig())) == 28
    assert len(window_starts(40, Occ3DBuildConfig(windows="all"))) == 30
    assert len(window_starts(10, Occ3DBuildConfig())) == 0
    assert len(window_starts(FRAMES, Occ3DBuildConfig(num_past=2, num_future=4, windows="all"))) == FRAMES - 5


def test_windows_frames_and_poses(built, world):
    sequences = built.sequences("val")
    assert len(sequences) == FRAMES - 10 and built.num_past == 5 and built.num_future == 6
    first = built.window(sequences[0])
    assert first["present"] == 4 and sequences[0].endswith("_0004") and len(first["frames"]) == 11
    source = open_occ3d(world.dataroot, world.version)
    scene = source.scene(source.scenes()[0].token)
    assert first["frames"] == [f.sample_token for f in scene.frames[:11]]
    future = built.future(sequences[0])
    assert future.semantics.shape == (6, *occ3d.SHAPE) and future.mask_camera.dtype == bool
    # stored in each frame's own ego frame: frame 5 of the scene equals its Occ3D file
    assert np.array_equal(future.semantics[0], source.read_labels(scene, scene.frames[5]).semantics)
    assert np.allclose(built.global_from_ego(first["frames"][0]), scene.frames[0].global_from_ego)
    summary = json.loads((built.root / "build_summary.json").read_text())
    assert summary["bytes_per_frame"] < 60_000  # measured 30 KB: half of Occ3D's own labels.npz (58 KB)


def test_build_resumes_and_rewrites_the_same_bytes(built, world):
    source = open_occ3d(world.dataroot, world.version)
    token = built.frame_tokens(built.sequences()[0])[3]
    path = frame_path(built.root, built._frames[token]["scene"], token)
    before, index = path.read_bytes(), (built.root / "occ3d_index.json").read_bytes()
    path.unlink()
    summary = run_occ3d_build(source, built.root, Occ3DBuildConfig(windows="all"), progress=False)
    assert summary["frames_written"] == 1 and summary["frames_existing"] == FRAMES - 1
    assert path.read_bytes() == before and (built.root / "occ3d_index.json").read_bytes() == index


def test_a_missing_labels_file_stops_the_build_naming_it(world, tmp_path):
    source = open_occ3d(world.dataroot, world.version)
    scene = source.scene(source.scenes()[0].token)
    labels = source.labels_path(scene.name, scene.frames[7].sample_token)
    labels.rename(labels.with_name("aside.npz"))
    try:
        with pytest.raises(Occ3DFormatError, match=f"{labels}: Occ3D labels file not found"):
            run_occ3d_build(source, tmp_path / "out", Occ3DBuildConfig(), progress=False)
    finally:
        labels.with_name("aside.npz").rename(labels)


def test_reference_forecasts_rank_as_expected(built):
    sid = built.sequences("val")[0]
    present = built.frame(built.frame_tokens(sid)[4]).semantics
    copy = reference_forecast(built, sid, "copy-present")
    assert copy.shape == (6, *occ3d.SHAPE) and all(np.array_equal(step, present) for step in copy)
    results = evaluate_occ3d(built, {"copy": "@copy-present", "cv": "@constant-velocity"}, "val", progress=False)
    # measured on this world: copy 24.3 / cv 56.9 mean mIoU (6 windows of both splits), cv ahead by > 30 points
    assert results["cv"]["mIoU"]["mean"] > results["copy"]["mIoU"]["mean"] + 15
    assert results["cv"]["IoU"]["1s"] > results["copy"]["IoU"]["1s"]


# (two of the four pairs: their per-class torch loop takes ~10 s a window on this CPU; the
# random windows of test_occ3d_metric cover both masks on pooled windows)
@pytest.mark.parametrize("method,mask", [("copy-present", "none"), ("constant-velocity", "camera")])
def test_occworld_metric_agrees_on_the_reference_forecasts(built, method, mask):
    reason = occworld_harness.missing_mirror()
    if reason:
        pytest.skip(reason)
    sid = built.sequences("val")[0]  # one window (their per-class torch loop is slow on the CPU)
    truth = built.future(sid)
    forecast = reference_forecast(built, sid, method)
    theirs = occworld_harness.occworld_scores([(truth.semantics, forecast, truth.mask_camera if mask == "camera"
                                                else None)])
    from test_occ3d_metric import our_lines

    from cam4docc.metrics.occ3d import Occ3DForecastIoU

    metric = Occ3DForecastIoU(mask=mask)
    metric.update(truth.semantics, forecast, truth.mask_camera if mask == "camera" else None)
    ours = metric.compute()
    assert our_lines(ours) == theirs["lines"]
    assert f"{ours['mIoU']['mean']:.2f}" == f"{theirs['mIoU_avg']:.2f}"
    assert f"{ours['IoU']['mean']:.2f}" == f"{theirs['IoU_avg']:.2f}"


def test_cli_build_and_eval(world, tmp_path, capsys):
    out = tmp_path / "built"
    assert main(["build", "--protocol", "occ3d", "--dataroot", str(world.dataroot), "--version", world.version,
                 "--out", str(out), "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["sequences"] == {"val": 1}  # OccWorld's count: L - 12
    assert (out / "build_config.yaml").is_file()
    result = tmp_path / "result.json"
    assert main(["eval", "--protocol", "occ3d", "--data", str(out), "--reference", "copy-present",
                 "--occ3d-mask", "camera", "--class-mean", "nanmean", "--no-progress", "--json", str(result)]) == 0
    printed = capsys.readouterr().out
    assert "mIoU 1s" in printed and "copy-present" in printed and "mask camera" in printed
    data = json.loads(result.read_text())
    entry = data["methods"]["copy-present"]
    assert entry["mask"] == "camera" and entry["class_mean"] == "nanmean" and data["config"]["protocol"] == "occ3d"
    assert set(entry["per_class"]) == set(occ3d.CLASS_NAMES[:17]) and entry["windows"] == 1
    assert main(["eval", "--protocol", "occ3d", "--data", str(tmp_path)]) == 2  # nothing to score: one line
    assert main(["eval", "--protocol", "occ3d", "--data", str(tmp_path), "--reference", "copy-present"]) == 2
    assert "occ3d_index.json: not found" in capsys.readouterr().err
