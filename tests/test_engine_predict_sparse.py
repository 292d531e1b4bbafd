"""The sparse forecast path (engine/predict.py forecast_to_sparse) against the dense one
(forecast_to_grid + instances_from_forecast + write_prediction), and sample_upsampled
against the full trilinear upsampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cam4docc import io
from cam4docc.config import GridConfig
from cam4docc.engine.config import load_experiment
from cam4docc.engine.predict import forecast_to_grid, forecast_to_sparse
from cam4docc.geometry import VoxelGrid
from cam4docc.instances import instances_from_forecast
from cam4docc.models import sample_upsampled


def small_config(num_classes_task: int = 3):
    config = load_experiment("tiny", [f"task={num_classes_task}"])
    config.model.grid = GridConfig((-6.4, -6.4, -1.6), (6.4, 6.4, 1.6), 0.2)  # 64 x 64 x 16
    config.model.__post_init__()
    return config, VoxelGrid((-6.4, -6.4, -1.6), (6.4, 6.4, 1.6), 0.2)


def test_sample_upsampled_equals_interpolate():
    torch.manual_seed(0)
    volume = torch.randn(3, 5, 4, 3)
    full = (20, 16, 9)
    dense = F.interpolate(volume[None], size=full, mode="trilinear", align_corners=False)[0]
    coords = torch.stack([torch.randint(0, s, (200,)) for s in full], dim=1)
    coords = torch.cat([coords, torch.tensor([[0, 0, 0], [19, 15, 8]])])  # the clamped borders
    sampled = sample_upsampled(volume, coords, full)
    expected = dense[:, coords[:, 0], coords[:, 1], coords[:, 2]]
    assert torch.allclose(sampled, expected, atol=1e-5)
    assert sample_upsampled(volume, torch.zeros(0, 3, dtype=torch.long), full).shape == (3, 0)


def _dense_files(logits, flow, config, grid, tmp_path):
    occupancy, metres = forecast_to_grid(logits, flow, config, grid.shape)
    instances = None if metres is None else instances_from_forecast(occupancy, metres, grid)
    io.write_prediction(tmp_path / "dense", "s", occupancy, instances=instances, flow=metres)
    return io.read_sparse_prediction(tmp_path / "dense", "s")


def _compare(logits, flow, config, grid, tmp_path):
    (tmp_path / "sparse").mkdir(exist_ok=True)
    (tmp_path / "dense").mkdir(exist_ok=True)
    dense = _dense_files(logits, flow, config, grid, tmp_path)
    io.write_sparse_prediction(tmp_path / "sparse", "s", forecast_to_sparse(logits, flow, config, grid))
    sparse = io.read_sparse_prediction(tmp_path / "sparse", "s")
    assert np.array_equal(dense.offsets, sparse.offsets) and np.array_equal(dense.index, sparse.index)
    assert np.array_equal(dense.values["label"], sparse.values["label"])
    assert sorted(dense.values) == sorted(sparse.values)
    if flow is not None:
        assert np.allclose(dense.values["flow"], sparse.values["flow"], atol=1e-4)
        assert np.array_equal(dense.values["instance"], sparse.values["instance"])
    return sparse


def test_sparse_forecast_equals_dense(tmp_path):
    config, grid = small_config(3)
    torch.manual_seed(1)
    coarse = config.model.voxel_grid().shape  # 8 x 8 x 2
    logits = torch.randn(5, 3, *coarse) * 2
    logits[:, 1, 2:4, 2:4] += 6  # a GMO blob per frame
    flow = torch.randn(5, 3, *coarse)
    sparse = _compare(logits, flow, config, grid, tmp_path)
    assert (sparse.values["label"] == io.GMO).any() and (sparse.values["instance"] > 0).any()


def test_sparse_forecast_empty_and_no_flow(tmp_path):
    config, grid = small_config(1)
    coarse = config.model.voxel_grid().shape
    logits = torch.zeros(5, 2, *coarse)
    logits[:, 0] = 5.0  # everything free: no voxel, no instance
    sparse = _compare(logits, torch.zeros(5, 3, *coarse), config, grid, tmp_path)
    assert len(sparse.index) == 0
    logits[:, 1, 0, 0, 0] = 10.0
    _compare(logits, None, config, grid, tmp_path / "noflow" if (tmp_path / "noflow").mkdir() is None else tmp_path)


@pytest.mark.parametrize("dense_fraction", [0.02, 1.0])  # frames of many candidates go dense / stay sparse
def test_occupied_classes_sparse_equals_upsample_to_grid(monkeypatch, dense_fraction):
    from cam4docc.models import occupied_classes_sparse, upsample, upsample_to_grid

    monkeypatch.setattr(upsample, "DENSE_FRACTION", dense_fraction)
    torch.manual_seed(2)
    for full in ((20, 16, 9), (24, 16, 6)):
        logits = torch.randn(3, 3, 5, 4, 3)
        logits[0, 0] += 3.0  # mostly free
        logits[1, 0] += 10.0  # all free: nothing listed
        dense = upsample_to_grid(logits, full).classes.reshape(3, -1)
        for t, (flat, classes) in enumerate(occupied_classes_sparse(logits, full)):
            expected = torch.nonzero(dense[t]).flatten()
            assert torch.equal(flat, expected) and torch.equal(classes, dense[t][expected])
        assert len(occupied_classes_sparse(logits, full)[1][0]) == 0


def test_instance_options_reach_the_tracking(tmp_path, capsys):
    from cam4docc.cli import main
    from cam4docc.config import load_section
    from cam4docc.instances import InstanceConfig

    def instance_config(overrides):
        return load_section(InstanceConfig, None, "instances", overrides)

    config, grid = small_config(3)
    torch.manual_seed(1)
    coarse = config.model.voxel_grid().shape
    logits = torch.randn(5, 3, *coarse) * 2
    logits[:, 1, 1:3, 1:3] += 6  # two GMO blobs per frame
    logits[:, 1, 5:7, 5:7] += 6
    flow = torch.randn(5, 3, *coarse)
    ids = {}
    for name, options in (("default", []), ("one", ["instances.max_instances=1"])):
        forecast = forecast_to_sparse(logits, flow, config, grid, instance_config=instance_config(options))
        ids[name] = set(np.unique(forecast.values["instance"]).tolist()) - {0}
    assert len(ids["default"]) >= 2 and len(ids["one"]) == 1
    assert instance_config(["instances.min_mass=2.5", "instances.window=3"]) == InstanceConfig(min_mass=2.5, window=3)
    with pytest.raises(ValueError, match="instances.window"):
        instance_config(["instances.window=4"])
    code = main(
        [
            "predict",
            "--ckpt",
            str(tmp_path / "none.ckpt"),
            "--data",
            str(tmp_path),
            "--out",
            str(tmp_path / "p"),
            "instances.bogus=1",
        ]
    )
    assert code == 2 and "instances.bogus" in capsys.readouterr().err
    code = main(["predict", "--ckpt", str(tmp_path / "none.ckpt"), "--data", str(tmp_path), "--out",
                 str(tmp_path / "p"), "model.voxel_factor=4", "instances.window=3"])
    assert code == 2 and "model.voxel_factor=4" in capsys.readouterr().err  # not silently dropped
