import numpy as np
import pytest

from cam4docc import io
from cam4docc.geometry import VoxelGrid
from cam4docc.io.sparse import SparseFrames, delta_decode, delta_encode
from cam4docc.tasks import TASKS

GRID = VoxelGrid((-2.0, -2.0, -1.0), (2.0, 2.0, 1.0), 0.2)  # 20 x 20 x 10


def _meta(split="train", sequence_id="scene-0001_0002"):
    frame = io.FrameMeta(t=0, sample_token="s", timestamp=0, lidar_token="l", lidar_path="p",
                         global_from_lidar=np.eye(4).tolist(), present_from_lidar=np.eye(4).tolist(), cameras=[])
    return io.SequenceMeta(sequence_id=sequence_id, split=split, scene_token="tok", scene_name="scene-0001",
                           frames=[frame], instances=[])


def _write_root(tmp_path, rng):
    io.write_index(tmp_path, io.DatasetIndex(grid=GRID, num_past=1, num_future=2, source="test", version="v",
                                             dataroot=".", has_fine=True, frame_interval=0.5))
    frames_gmo, frames_fine = [], []
    for _t in range(3):
        gmo = rng.choice(GRID.num_voxels, 30, replace=False)
        frames_gmo.append((gmo, {"instance": rng.integers(1, 3, 30).astype(np.uint16)}))
        fine = np.setdiff1d(rng.choice(GRID.num_voxels, 60, replace=False), gmo)
        cls = rng.choice(np.array([1, 4, 11, 255], np.uint8), len(fine))
        instance = np.where(cls == 4, 1, 0).astype(np.uint16)
        frames_fine.append((fine, {"cls": cls, "instance": instance}))
    centres = rng.normal(size=(4, 3, 3)).astype(np.float32)
    centres[0, 2] = np.nan  # instance 2 absent at t = -1: its flow at t = 0 points to its own centre
    gmo = SparseFrames.from_frames(GRID.shape, frames_gmo)
    fine = SparseFrames.from_frames(GRID.shape, frames_fine)
    io.write_sequence(tmp_path, _meta(), gmo, centres, fine)
    return gmo, fine, centres


def test_a_root_of_an_older_format_is_refused_with_rebuild(tmp_path):
    import json

    _write_root(tmp_path, np.random.default_rng(1))
    index = json.loads((tmp_path / "index.json").read_text())
    (tmp_path / "index.json").write_text(json.dumps({**index, "format_version": 1}))
    with pytest.raises(io.LabelFormatError, match="format_version 1.*rebuild"):
        io.SequenceLabels(tmp_path, "scene-0001_0002")
    (tmp_path / "index.json").write_text(json.dumps({**index, "format_version": 2}))  # (before the varints: read)
    assert io.SequenceLabels(tmp_path, "scene-0001_0002").sparse_labels(1).num_frames > 0


def test_delta_codec_round_trip():
    offsets = np.array([0, 3, 3, 5])
    index = np.array([4, 9, 10, 0, 7])
    np.testing.assert_array_equal(delta_decode(delta_encode(index, offsets), offsets), index)
    frames = SparseFrames((2, 2, 3), offsets, index, {"label": np.ones(5, np.uint8)})
    arrays = frames.encode("x")
    np.testing.assert_array_equal(SparseFrames.decode(arrays, "x", (2, 2, 3)).index, index)
    arrays["x/first"] = arrays["x/first"] + np.array([0, 0, 5])  # the last frame ends at 12 of 12 voxels
    with pytest.raises(ValueError, match="outside the"):
        SparseFrames.decode(arrays, "x", (2, 2, 3))


def test_labels_round_trip_bit_exact_and_task_merge(tmp_path):
    rng = np.random.default_rng(0)
    gmo, fine, centres = _write_root(tmp_path, rng)
    assert io.list_sequences(tmp_path, "train") == ["scene-0001_0002"]
    assert io.list_sequences(tmp_path, "val") == []
    labels = io.SequenceLabels(tmp_path, "scene-0001_0002")
    np.testing.assert_array_equal(labels.gmo.index, gmo.index)
    np.testing.assert_array_equal(labels.fine.values["cls"], fine.values["cls"])
    np.testing.assert_array_equal(labels.centres, centres)

    dense = {task: io.read_labels(tmp_path, "scene-0001_0002", task) for task in TASKS}
    for _task, array in dense.items():
        assert array.shape == (3, 20, 20, 10) and array.dtype == np.uint8
    for t in range(3):
        g, _ = gmo.frame(t)
        f, v = fine.frame(t)
        flat = {task: dense[task][t].reshape(-1) for task in TASKS}
        assert (flat[1] == io.GMO).sum() == len(g) and set(np.unique(flat[1])) <= {0, 1}
        np.testing.assert_array_equal(flat[2][f[v["cls"] == 4]], io.GMO)
        np.testing.assert_array_equal(flat[2][f[v["cls"] == 255]], io.IGNORE)
        np.testing.assert_array_equal(flat[2][f[np.isin(v["cls"], [1, 11])]], io.FREE)
        np.testing.assert_array_equal(flat[3][g], io.GMO)
        np.testing.assert_array_equal(flat[3][f[np.isin(v["cls"], [1, 11])]], io.GSO)
        np.testing.assert_array_equal(flat[3][f[v["cls"] == 4]], io.IGNORE)  # fine GMO outside boxes
        np.testing.assert_array_equal(flat[4][f[np.isin(v["cls"], [1, 11])]], io.GSO)
        np.testing.assert_array_equal(flat[4][f[v["cls"] == 4]], io.GMO)


def test_flow_points_to_previous_centre(tmp_path):
    rng = np.random.default_rng(1)
    gmo, _, centres = _write_root(tmp_path, rng)
    flows = io.read_flow(tmp_path, "scene-0001_0002")
    for t, (index, flow) in enumerate(flows):
        flat, values = gmo.frame(t)
        np.testing.assert_array_equal(GRID.flatten(index), flat)
        ids = values["instance"].astype(int)
        target = centres[t, ids]  # frame t - 1 is row t (rows start at t = -1)
        if t == 0:
            target = np.where(np.isnan(target), centres[1, ids], target)
        np.testing.assert_allclose(flow, target - GRID.flat_to_centre(flat), rtol=1e-6)


def test_missing_root_and_sequence_name_the_problem(tmp_path):
    with pytest.raises(io.LabelFormatError, match="index.json"):
        io.list_sequences(tmp_path)
    _write_root(tmp_path, np.random.default_rng(2))
    with pytest.raises(io.LabelFormatError, match="nope"):
        io.read_labels(tmp_path, "nope", 1)


def test_prediction_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    occupancy = rng.choice(np.array([0, 0, 0, 1, 2], np.uint8), size=(3, 20, 20, 10))
    instances = np.where(occupancy == 1, rng.integers(1, 4, occupancy.shape), 0)
    flow = rng.normal(size=(3, 3, 20, 20, 10)).astype(np.float32)
    io.write_prediction(tmp_path, "seq", occupancy, instances=instances, flow=flow)
    back = io.read_prediction(tmp_path, "seq")
    np.testing.assert_array_equal(back["occupancy"], occupancy)
    np.testing.assert_array_equal(back["instances"], instances)
    for t, (flat, vectors) in enumerate(back["flow"]):
        np.testing.assert_array_equal(vectors, flow[t].reshape(3, -1)[:, flat].T)
    labels_only = io.read_sparse_prediction(tmp_path, "seq", payloads=())  # what eval without VPQ reads
    assert sorted(labels_only.values) == ["label"]
    np.testing.assert_array_equal(labels_only.to_dense("label"), occupancy)
    assert sorted(io.read_sparse_prediction(tmp_path, "seq", ("instance",)).values) == ["instance", "label"]
    with pytest.raises(ValueError, match="ignore"):
        io.write_prediction(tmp_path, "bad", np.full((3, 20, 20, 10), 255, np.uint8))
    with pytest.raises(ValueError, match="shape"):
        io.write_prediction(tmp_path, "bad", occupancy, flow=flow[:, :2])


def test_write_sequence_is_byte_identical_when_repeated(tmp_path, monkeypatch):
    import time

    gmo, fine, centres = _write_root(tmp_path / "a", np.random.default_rng(4))
    files = lambda: {str(p): p.read_bytes() for p in (tmp_path / "a" / "train").rglob("*") if p.is_file()}  # noqa: E731
    first = files()
    assert any("/frames/" in name for name in first)  # the fine labels' key-frame files
    later = time.time() + 3600  # a rebuild an hour later: zip members must not carry the clock
    monkeypatch.setattr(time, "time", lambda: later)
    io.write_sequence(tmp_path / "a", _meta(), gmo, centres, fine)
    assert files() == first


def test_sparse_prediction_writer_matches_dense_writer(tmp_path):
    rng = np.random.default_rng(4)
    occupancy = rng.choice(np.array([0, 0, 1, 2], np.uint8), size=(2, 20, 20, 10))
    flow = rng.normal(size=(2, 3, 20, 20, 10)).astype(np.float32)
    io.write_prediction(tmp_path / "dense", "seq", occupancy, flow=flow)
    sparse = io.read_sparse_prediction(tmp_path / "dense", "seq")
    io.write_sparse_prediction(tmp_path / "sparse", "seq", sparse)
    again = io.read_sparse_prediction(tmp_path / "sparse", "seq")
    np.testing.assert_array_equal(again.index, sparse.index)
    np.testing.assert_array_equal(again.values["flow"], sparse.values["flow"])
    bad = SparseFrames(sparse.shape, sparse.offsets, sparse.index, {"label": np.zeros_like(sparse.values["label"])})
    with pytest.raises(ValueError, match="only occupied"):
        io.write_sparse_prediction(tmp_path / "bad", "seq", bad)


def test_atomic_writes_have_the_usual_file_mode(tmp_path):
    import os
    import stat

    from cam4docc.io.atomic import atomic_write_text

    atomic_write_text(tmp_path / "a.txt", "x")
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o666 & ~mask
