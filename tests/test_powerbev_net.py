"""PowerBEV (``name: powerbev``) in our pipeline, without the mirrors: the presets, the forward /
loss / backward on our batch contract, the BEV targets derived from our labels, PowerBEV-3D's
full-grid forecast, and train -> predict -> eval on the synthetic world."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cam4docc import geometry, io
from cam4docc.engine.config import load_experiment
from cam4docc.models import build_loss, build_model, expected_input_shapes
from cam4docc.models.baselines.powerbev_losses import bev_targets
from cam4docc.models.baselines.powerbev_net import PowerBEVNet, bev_shape, ego_from_lidar
from cam4docc.synthetic import sensors

HALF_WIDTH = 12.8  # a 128 x 128 x 40 label grid (16 x 16 x 5 model voxels): small worlds, fast eval


def tiny(*overrides: str, small_grid: bool = False):
    grid = [f"model.grid.lower=[{-HALF_WIDTH}, {-HALF_WIDTH}, -5.0]",
            f"model.grid.upper=[{HALF_WIDTH}, {HALF_WIDTH}, 3.0]"] if small_grid else []
    return load_experiment("baselines/powerbev_tiny", [*grid, *overrides])


def synthetic_batch(cfg, seed: int = 0) -> dict:
    """The contract's batch for the synthetic rig (two samples), random images and labels."""
    g = torch.Generator().manual_seed(seed)
    shapes = expected_input_shapes(cfg, 2)
    lidar_from_ego = np.linalg.inv(sensors.ego_from_lidar())
    lidar_from_camera = np.stack([lidar_from_ego @ c.ego_from_camera() for c in sensors.CAMERAS])
    intrinsics = np.stack([c.intrinsic(cfg.image_size) for c in sensors.CAMERAS])
    batch = {"images": torch.randn(shapes["images"], generator=g),
             "intrinsics": torch.from_numpy(intrinsics).float().expand(shapes["intrinsics"]).clone(),
             "lidar_from_camera":
                 torch.from_numpy(lidar_from_camera).float().expand(shapes["lidar_from_camera"]).clone(),
             "present_from_lidar": torch.eye(4).expand(shapes["present_from_lidar"]).clone()}
    grid = cfg.voxel_grid().shape
    batch["labels"] = (torch.rand(2, cfg.num_output_frames, *grid, generator=g) < 0.05).long()
    batch["flow_mask"] = batch["labels"] == io.GMO
    batch["flow"] = torch.randn(2, cfg.num_output_frames, 3, *grid, generator=g)
    batch["flow"][~batch["flow_mask"][:, :, None].expand_as(batch["flow"])] = float("nan")  # never read
    return batch


def test_presets_and_parameters():
    long = load_experiment("powerbev").model
    assert (long.name, long.image_size, long.feature_stride, long.num_depth_bins) == ("powerbev", (224, 480), 8, 48)
    assert bev_shape(long) == (200, 200) and long.loss.depth_weight == 0.0
    with torch.device("meta"):
        model = build_model(long.__class__(**{**long.__dict__, "pretrained": None}))
    assert sum(p.numel() for p in model.parameters()) == 38_893_350  # PowerBEV's own count (test_powerbev_reference)
    assert bev_shape(tiny().model) == (64, 64)


def test_forward_loss_backward_on_our_batch():
    cfg = tiny().model
    torch.manual_seed(0)
    model, loss = build_model(cfg), build_loss(cfg)
    batch = synthetic_batch(cfg)
    out = model(batch)
    assert out["bev_segmentation"].shape == out["bev_flow"].shape == (2, 6, 2, 64, 64)  # t = -1..4
    assert out["occupancy_logits"].shape == (2, 5, 2, *cfg.voxel_grid().shape)
    assert out["flow"].shape == (2, 5, 3, *cfg.voxel_grid().shape)
    losses = loss(out, batch)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    for part in (model.encoder.trunk.features[0][0].weight, model.segmentation_head.out.bias,
                 model.flow_branch.encoder[0][0].body.conv.weight, model.segmentation_uncertainty):
        assert part.grad is not None and float(part.grad.abs().sum()) > 0


def test_bev_targets_read_the_column_under_each_cell():
    """One GMO column of the model grid at LiDAR (x, y) = (8.8, 4.0) m and flow +1 model voxel in
    LiDAR x: its BEV cell (ego (4.94, -8.8) m) is GMO, the flow points -1 cell along ego Y."""
    cfg = tiny().model
    grid = cfg.voxel_grid()  # 64 x 64 x 5 at 1.6 m
    labels = torch.zeros(1, 5, *grid.shape, dtype=torch.long)
    i, j = (int((c - lo) / grid.voxel_size) for c, lo in zip((8.8, 4.0), grid.lower[:2]))
    labels[0, :, i, j, 2] = io.GMO
    flow = torch.zeros(1, 5, 3, *grid.shape)
    flow[0, :, 0, i, j, 2] = 1.0
    seg, planar = bev_targets({"labels": labels, "flow": flow, "flow_mask": labels == io.GMO}, cfg,
                              torch.as_tensor(ego_from_lidar(cfg), dtype=torch.float32))
    assert seg.shape == (1, 6, 1, 64, 64) and bool((seg[:, 0] == io.IGNORE).all())  # t = -1 unlabelled
    cells = torch.nonzero(seg[0, 1, 0] == 1)
    centre = cells.float().mean(0) * 1.6 - 51.2 + 0.8  # ego metres of the GMO cells
    assert torch.allclose(centre, torch.tensor([0.944 + 4.0, -8.8]), atol=1.6)
    for r, c in cells.tolist():
        assert planar[0, 1, :, r, c].tolist() == pytest.approx([-1.0, 0.0], abs=1e-5)  # (along Y, along X)
    assert bool((planar[0, 1, :, seg[0, 1, 0] != 1] == io.IGNORE).all())


def test_powerbev3d_forecast_is_the_lifted_instances():
    cfg = tiny(small_grid=True).model
    model = PowerBEVNet(cfg).eval()
    segmentation = torch.zeros(1, 6, 2, 64, 64)
    segmentation[:, :, 0] = 3.0
    segmentation[:, :, 1, 33:35, 30:33] = 8.0  # a car just ahead (rows: +x), standing still,
    segmentation[:, :, 1, 34, 31] = 9.0  # its centre the most confident cell
    rows, cols = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
    flow = torch.stack([31.0 - cols, 34.0 - rows]).expand(1, 6, 2, 64, 64).clone()  # to the centre: (Y, X)
    outputs = {"bev_segmentation": segmentation, "bev_flow": flow}
    grid = geometry.VoxelGrid.from_config(cfg.grid)
    forecast = model.sparse_forecast(outputs, 0, grid)
    assert forecast.num_frames == 5
    for t in range(5):
        flat, values = forecast.frame(t)
        assert len(flat) > 0 and set(values["label"].tolist()) == {io.GMO}
        assert set(values["instance"].tolist()) == {1}  # one instance, tracked through the frames
        z = grid.index_to_centre(grid.unflatten(flat))[:, 2]
        assert z.min() > -2.1 and z.max() < 0.0  # ego -0.2 .. 1.6 m, the LiDAR 1.84 m up
        assert np.abs(values["flow"]).max() <= 2 * 1.6 and np.allclose(values["flow"][:, 2], 0.0)


def test_train_predict_eval_on_the_synthetic_world(small_built_world, tmp_path):
    from cam4docc.engine.evaluate import evaluate
    from cam4docc.engine.predict import predict
    from cam4docc.engine.train import train

    config = tiny("trainer.max_steps=2", "data.workers=0", "trainer.accelerator=cpu", "trainer.progress_bar=false",
                  "trainer.limit_val_batches=0", small_grid=True)
    trained = train(config, small_built_world, tmp_path / "run")
    assert trained["status"] == "finished" and trained["global_step"] == 2
    assert np.isfinite(trained["metrics"]["train/total"])
    predicted = predict(trained["checkpoint"], str(small_built_world), str(tmp_path / "pred"), workers=0)
    val = io.list_sequences(small_built_world, "val")
    assert predicted["sequences"] == len(val) > 0
    result = evaluate(small_built_world, tmp_path / "pred", 1, vpq=True, split="val", progress=False)
    assert result["sequences"] == len(val) and 0.0 <= result["IoU_c"]["GMO"] <= 100.0


def test_centres_come_from_the_present_unless_the_past_frame_was_trained():
    """A model trained on our labels (t = 0..Nf) leaves PowerBEV's frame t = -1 untrained: its
    centres are found in the present (the default); PowerBEV's own weights find them at t = -1."""
    from cam4docc.models.baselines.powerbev_instances import predict_instances

    segmentation = torch.zeros(1, 6, 2, 64, 64)
    segmentation[:, :, 0] = 3.0
    segmentation[:, 1:, 1, 33:35, 30:33] = 8.0  # a car from t = 0 on; t = -1 (untrained) sees none
    segmentation[:, 1:, 1, 34, 31] = 9.0  # its centre the most confident cell
    flow = torch.zeros(1, 6, 2, 64, 64)
    present = predict_instances(segmentation, flow, 51.2, centres_from_past=False)
    past = predict_instances(segmentation, flow, 51.2, centres_from_past=True)
    assert int(present[0, 1:].amax()) == 1 and bool((present[0, 1:, 33:35, 30:33] == 1).all())
    assert int(past.abs().sum()) == 0  # no centre at t = -1: no instance, so nothing is lifted
    assert not tiny().model.powerbev.centres_from_past
