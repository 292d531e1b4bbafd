"""OCFNet*: OCFNet's occupancy with PowerBEV-3D's flow where both forecast GMO, and the
multi-method VPQ table of ``cam4docc eval --pred NAME=DIR ...``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cam4docc import io
from cam4docc.instances.ocfnet_star import CombineError, combine_frames, combine_ocfnet_star


def sparse_forecast(shape, frames):
    """frames: per t a dict flat index -> (label, flow xyz)."""
    built = []
    for frame in frames:
        index = np.array(sorted(frame), np.int64)
        built.append((index, {"label": np.array([frame[i][0] for i in index], np.uint8),
                              "flow": np.array([frame[i][1] for i in index], np.float32).reshape(-1, 3)}))
    return io.SparseFrames.from_frames(shape, built)


def test_combine_frames_takes_powerbev_flow_on_the_shared_gmo_voxels_only():
    shape = (4, 4, 2)
    ocfnet = sparse_forecast(shape, [
        {1: (1, (1, 0, 0)), 2: (1, (2, 0, 0)), 3: (2, (0, 0, 0)), 7: (1, (7, 0, 0))},
        {},  # an empty frame
    ])
    powerbev = sparse_forecast(shape, [
        {2: (1, (0, 2, 0)), 3: (1, (0, 3, 0)), 7: (1, (0, 7, 0)), 9: (1, (0, 9, 0))},
        {5: (1, (0, 5, 0))},
    ])
    indices, flows, replaced = combine_frames(ocfnet, powerbev)
    assert [i.tolist() for i in indices] == [[1, 2, 7], []]  # OCFNet's GMO voxels (3 is GSO there)
    np.testing.assert_array_equal(flows[0], [[1, 0, 0], [0, 2, 0], [0, 7, 0]])
    assert flows[1].shape == (0, 3) and replaced == 2
    with pytest.raises(CombineError, match="do not match"):
        combine_frames(ocfnet, sparse_forecast(shape, [{}]))
    no_flow = io.SparseFrames.from_frames(shape, [(np.array([1]), {"label": np.array([1], np.uint8)})] * 2)
    with pytest.raises(CombineError, match="no flow"):
        combine_frames(no_flow, powerbev, "ocfnet/x.npz")


@pytest.fixture(scope="module")
def built_world(mini_world, tmp_path_factory):
    from cam4docc.builder.config import BuildConfig
    from cam4docc.builder.runner import run_build
    from cam4docc.config import GridConfig
    from cam4docc.sources.nuscenes import NuScenesSource

    out = tmp_path_factory.mktemp("star_built")
    grid = GridConfig((-25.6, -25.6, -5.0), (25.6, 25.6, 3.0), 0.2)
    run_build(NuScenesSource(mini_world.dataroot, mini_world.version), out, BuildConfig(grid=grid),
              workers=1, progress=False)
    return out


def write_forecasts_from_labels(root, out, flow_of, extra_gmo: int = 0):
    """Forecasts of the val split = the ground-truth task-1 occupancy with ``flow_of(true_flow, rng)`` as flow;
    ``extra_gmo`` random free voxels per frame added as GMO (flow 0)."""
    rng = np.random.default_rng(0)
    for sequence_id in io.list_sequences(root, "val"):
        labels = io.SequenceLabels(root, sequence_id)
        gt = labels.sparse_labels(1)
        frames = []
        for t, (flow_index, flow) in enumerate(labels.flow(1)):
            index, values = gt.frame(t)
            keep = values["label"] == io.GMO
            index = index[keep]
            assert np.array_equal(np.sort(flow_index), index)
            order = np.argsort(flow_index)
            metres = flow_of(np.asarray(flow, np.float32)[order], rng)
            free = np.setdiff1d(rng.integers(0, int(np.prod(gt.shape)), extra_gmo), index)
            index = np.concatenate([index, free])
            metres = np.concatenate([metres, np.zeros((len(free), 3), np.float32)])
            frames.append((index, {"label": np.full(len(index), io.GMO, np.uint8), "flow": metres}))
        io.write_sparse_prediction(out, sequence_id, io.SparseFrames.from_frames(gt.shape, frames))


def test_ocfnet_star_takes_the_good_flow_and_keeps_ocfnet_occupancy(built_world, tmp_path, capsys):
    from cam4docc.cli import main
    from cam4docc.engine.evaluate import evaluate

    # OCFNet: exact occupancy, flow scrambled (points anywhere within 10 m); PowerBEV-3D: the true
    # flow, with false GMO voxels that OCFNet* must not take over.
    write_forecasts_from_labels(built_world, tmp_path / "ocfnet",
                                lambda flow, rng: rng.uniform(-10, 10, flow.shape).astype(np.float32))
    write_forecasts_from_labels(built_world, tmp_path / "powerbev", lambda flow, rng: flow, extra_gmo=200)
    assert main(["ocfnet-star", "--ocfnet", str(tmp_path / "ocfnet"), "--powerbev", str(tmp_path / "powerbev"),
                 "--out", str(tmp_path / "star"), "--data", str(built_world)]) == 0
    assert "100.0 % of GMO voxels take PowerBEV-3D's flow" in capsys.readouterr().out
    result = json.loads((tmp_path / "star" / "result.json").read_text())
    sequences = io.list_sequences(built_world, "val")
    assert result["sequences"] == len(sequences) and result["voxels_with_powerbev_flow"] == result["gmo_voxels"] > 0
    for sequence_id in sequences:
        star = io.read_prediction(tmp_path / "star", sequence_id)
        ocfnet = io.read_prediction(tmp_path / "ocfnet", sequence_id)
        assert np.array_equal(star["occupancy"], ocfnet["occupancy"])
        assert (star["instances"][star["occupancy"] == io.GMO] > 0).any()
        for (_index, flow), gt in zip(star["flow"], io.SequenceLabels(built_world, sequence_id).flow(1)):
            order = np.argsort(gt[0])
            np.testing.assert_allclose(flow, np.asarray(gt[1])[order], atol=1e-6)

    vpq = evaluate(built_world, tmp_path / "star", 1, vpq=True, split="val", progress=False)["VPQ"]
    assert vpq == pytest.approx(100.0)  # the true flow on exact occupancy recovers every instance

    # one table row per method
    ocfnet_only = tmp_path / "ocfnet_instances"
    ocfnet_only.mkdir()
    for sequence_id in sequences:  # OCFNet with instances from its own (scrambled) flow
        sparse = io.read_sparse_prediction(tmp_path / "ocfnet", sequence_id)
        indices = [sparse.frame(t)[0] for t in range(sparse.num_frames)]
        flows = [sparse.frame(t)[1]["flow"] for t in range(sparse.num_frames)]
        from cam4docc.instances import track_flat

        ids = track_flat(indices, flows, io.read_index(built_world).grid)
        sparse.values["instance"] = ids.values["instance"]
        io.write_sparse_prediction(ocfnet_only, sequence_id, sparse)
    json_path = tmp_path / "table.json"
    assert main(["eval", "--data", str(built_world), "--pred", f"OCFNet={ocfnet_only}",
                 "--pred", f"OCFNet*={tmp_path / 'star'}", "--task", "1", "--split", "val", "--vpq", "--no-progress",
                 "--json", str(json_path)]) == 0
    vpq_table = capsys.readouterr().out.split("3D instance prediction")[1]
    rows = [[cell.strip() for cell in line.strip("|").split("|")] for line in vpq_table.splitlines()]
    rows = {cells[0]: cells for cells in rows if len(cells) > 1 and cells[0].startswith("OCFNet")}
    assert set(rows) == {"OCFNet", "OCFNet*"}
    assert float(rows["OCFNet*"][1]) == pytest.approx(100.0, abs=0.01)  # the VPQ column
    table = json.loads(json_path.read_text())
    assert table["methods"]["OCFNet*"]["VPQ"] == pytest.approx(100.0)
    assert table["methods"]["OCFNet"]["VPQ"] < table["methods"]["OCFNet*"]["VPQ"]
    # the same occupancy: the same IoU in both rows
    assert table["methods"]["OCFNet"]["IoU_f"] == table["methods"]["OCFNet*"]["IoU_f"]


def test_missing_and_mismatched_inputs_name_the_problem(built_world, tmp_path, capsys):
    from cam4docc.cli import main

    write_forecasts_from_labels(built_world, tmp_path / "ocfnet", lambda flow, rng: flow)
    (tmp_path / "powerbev").mkdir()
    with pytest.raises(CombineError, match="no PowerBEV-3D forecast"):
        combine_ocfnet_star(tmp_path / "ocfnet", tmp_path / "powerbev", tmp_path / "star", data_root=built_world,
                            progress=False)
    with pytest.raises(CombineError, match="grid or a built root"):
        combine_ocfnet_star(tmp_path / "ocfnet", tmp_path / "powerbev", tmp_path / "star")
    with pytest.raises(CombineError, match="no forecasts"):
        combine_ocfnet_star(tmp_path / "powerbev", tmp_path / "powerbev", tmp_path / "star", data_root=built_world)
    assert main(["eval", "--data", str(built_world), "--pred", str(tmp_path / "ocfnet"), "--pred", "x",
                 "--task", "1"]) == 2
    assert "NAME=DIR" in capsys.readouterr().err
