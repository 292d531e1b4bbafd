"""The static-world and BEV-OCFNet baselines: the model contract, the BEV lifting and targets
against slow references, and train -> predict -> eval on the synthetic world."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cam4docc import io
from cam4docc.config import ConfigError
from cam4docc.engine.config import load_experiment
from cam4docc.models import build_loss, build_model, expected_input_shapes, upsample_to_grid
from cam4docc.models.baselines import BEVOCFNetLoss, StaticWorldLoss, bev_targets, lift_bev
from cam4docc.models.baselines.bev_ocfnet import height_band
from cam4docc.models.losses import OCFNetLoss

HALF_WIDTH = 12.8  # label grid 128 x 128 x 40 at 0.2 m -> 16 x 16 x 5 model voxels (tiny, factor 8)


@pytest.fixture(autouse=True)
def single_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny convolutions on a shared CPU: OpenMP spinning only slows them
    yield
    torch.set_num_threads(threads)


def tiny(name: str, *overrides: str):
    return load_experiment(f"baselines/{name}", [
        f"model.grid.lower=[{-HALF_WIDTH}, {-HALF_WIDTH}, -5.0]", f"model.grid.upper=[{HALF_WIDTH}, {HALF_WIDTH}, 3.0]",
        *overrides,
    ])


def random_batch(cfg, seed: int = 0) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    shapes = expected_input_shapes(cfg, 2)
    height, width = cfg.image_size
    batch = {"images": torch.randn(shapes["images"], generator=generator)}
    intrinsics = torch.tensor([[40.0, 0, width / 2], [0, 40.0, height / 2], [0, 0, 1]])
    batch["intrinsics"] = intrinsics.expand(shapes["intrinsics"]).clone()
    # cameras looking along +x (camera z forward -> lidar x), 1.5 m up
    camera = torch.tensor([[0.0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]])
    batch["lidar_from_camera"] = camera.expand(shapes["lidar_from_camera"]).clone()
    batch["present_from_lidar"] = torch.eye(4).expand(shapes["present_from_lidar"]).clone()
    batch["relative_pose"] = torch.zeros(shapes["relative_pose"])
    grid = cfg.voxel_grid().shape
    frames = cfg.num_output_frames
    batch["labels"] = torch.randint(0, cfg.num_classes, (2, frames, *grid), generator=generator)
    batch["labels"][0, 0, 0, 0] = 255
    batch["flow"] = torch.randn(2, frames, 3, *grid, generator=generator)
    batch["flow_mask"] = batch["labels"] == io.GMO
    batch["flow"][~batch["flow_mask"][:, :, None].expand_as(batch["flow"])] = float("nan")  # never read
    batch["depth"] = torch.rand(2, len(cfg.cameras), height, width, generator=generator) * 40
    return batch


# --------------------------------------------------------------------------- registry and losses
def test_models_and_losses_are_registered_by_name():
    static = tiny("static_world").model
    power = tiny("bev_ocfnet").model
    assert isinstance(build_loss(static), StaticWorldLoss) and isinstance(build_loss(power), BEVOCFNetLoss)
    assert isinstance(build_loss(tiny("static_world", "model.name=ocfnet").model), OCFNetLoss)
    assert power.loss.depth_weight == 0.0  # PowerBEV has no depth supervision
    with pytest.raises(ConfigError, match="bev_ocfnet"):
        build_model(tiny("static_world", "model.name=nope").model)
    with pytest.raises(ConfigError, match="z_low < z_high"):
        tiny("bev_ocfnet", "model.bev.z_low=1.0", "model.bev.z_high=0.0")
    with pytest.raises(ConfigError, match="height band"):  # between two 1.6 m voxel centres
        build_model(tiny("bev_ocfnet", "model.bev.z_low=-0.9", "model.bev.z_high=0.5").model)


def test_height_band_is_the_voxels_whose_centre_is_inside():
    # paper resolution 0.8 m: centres -4.6 ... 2.6; the default band [-1.84, 0.36] keeps -1.4, -0.6, 0.2
    paper = load_experiment("ocfnet/paper", ["model.name=bev_ocfnet"]).model
    assert np.flatnonzero(height_band(paper)).tolist() == [4, 5, 6]
    assert np.flatnonzero(height_band(tiny("bev_ocfnet").model)).tolist() == [2]  # 1.6 m: centre -1.0


# --------------------------------------------------------------------------- static world
@pytest.mark.parametrize("task, gmo_classes", [(1, "one"), (3, "one"), (3, "eight")])
def test_static_world_repeats_the_present_and_reads_only_t0(task, gmo_classes):
    cfg = tiny("static_world", f"task={task}", "model.occupancy_prior=null", f"data.gmo_classes={gmo_classes}").model
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    batch = random_batch(cfg)
    with torch.no_grad():
        out = model(batch)
        changed = dict(batch, images=batch["images"].clone())
        changed["images"][:, :-1] = torch.randn_like(changed["images"][:, :-1])  # past frames only
        again = model(changed)
    logits = out["occupancy_logits"]
    assert logits.shape == (2, cfg.num_output_frames, cfg.num_classes, *cfg.voxel_grid().shape)
    for t in range(1, cfg.num_output_frames):
        assert torch.equal(logits[:, t], logits[:, 0])
    assert not out["flow"].any() and out["flow"].shape == (2, cfg.num_output_frames, 3, *cfg.voxel_grid().shape)
    assert torch.equal(again["occupancy_logits"], logits)
    model.train()
    losses = build_loss(cfg)(model(batch), batch)
    assert torch.isfinite(losses["total"]) and float(losses["flow"]) == 0.0
    losses["total"].backward()
    assert model.image_encoder.trunk.features[0][0].weight.grad.abs().sum() > 0


def test_static_world_loss_uses_t0_labels_only():
    cfg = tiny("static_world").model
    loss = build_loss(cfg)
    batch = random_batch(cfg)
    logits = torch.randn(2, cfg.num_output_frames, 2, *cfg.voxel_grid().shape)
    outputs = {"occupancy_logits": logits, "flow": torch.zeros(1), "depth_logits": torch.randn(2, 6, 28, 8, 14)}
    other = dict(batch, labels=batch["labels"].clone())
    other["labels"][:, 1:] = 1 - other["labels"][:, 1:].clamp(0, 1)
    assert float(loss(outputs, batch)["occupancy"]) == pytest.approx(float(loss(outputs, other)["occupancy"]))
    reference = OCFNetLoss(cfg.loss, cfg.depth_bins).occupancy_loss(logits[:, :1], batch["labels"][:, :1])
    assert float(loss(outputs, batch)["occupancy"]) == pytest.approx(float(reference[0]))


# ---------------------------------------------------------------- BEV-OCFNet (the former PowerBEV-3D stand-in)
@pytest.mark.parametrize("gmo_classes", [1, 8])
def test_bev_targets_match_column_loops(gmo_classes):
    """A column's BEV label is its highest GMO class id (GSO, id gmo_classes + 1, is background)."""
    generator = torch.Generator().manual_seed(3)
    labels = torch.randint(0, gmo_classes + 2, (2, 3, 4, 5, 6), generator=generator)
    labels[0, 0, 1, 1] = 255  # an all-ignored column
    labels[0, 0, 1, 2, :3] = 255  # partly ignored, no GMO -> background
    labels[0, 0, 1, 2, 3:] = 0
    labels[1, 2, 3, 4, :] = gmo_classes + 1  # GSO only
    is_gmo = (labels >= 1) & (labels <= gmo_classes)
    mask = is_gmo & (torch.rand(labels.shape, generator=generator) > 0.3)
    flow = torch.randn(2, 3, 3, 4, 5, 6, generator=generator)
    flow[~mask[:, :, None].expand_as(flow)] = float("nan")
    bev, bev_flow, bev_mask = bev_targets(labels, flow, mask, gmo_classes)
    assert set(bev.unique().tolist()) <= set(range(gmo_classes + 1)) | {255} and int(bev[1, 2, 3, 4]) == 0
    for b, t, x, y in np.ndindex(2, 3, 4, 5):
        column = labels[b, t, x, y]
        gmo = [int(c) for c in column if 1 <= c <= gmo_classes]
        expected = max(gmo) if gmo else (255 if (column == 255).all() else 0)
        assert int(bev[b, t, x, y]) == expected
        m = mask[b, t, x, y]
        assert bool(bev_mask[b, t, x, y]) == bool(m.any())
        if m.any():
            np.testing.assert_allclose(bev_flow[b, t, :, x, y].numpy(), flow[b, t, :2, x, y][:, m].mean(1).numpy(),
                                       rtol=1e-5, atol=1e-6)
        else:
            assert not bev_flow[b, t, :, x, y].any()


@pytest.mark.parametrize("classes", [2, 3])
def test_lifted_bev_is_gmo_exactly_over_the_band_at_full_resolution(classes):
    band = torch.tensor([False, True, True, False, False])  # model voxels 1, 2 of 5
    bev_logits = torch.zeros(1, 2, 2, 4, 4)
    bev_logits[:, :, 1] = -3.0
    bev_logits[:, 0, 1, 1:3, 1:3] = 0.7  # a weak GMO 2 x 2 block at t = 0
    bev_logits[:, 1, 1, 0, 0] = 9.0  # a strong corner cell at t = 1
    bev_flow = torch.randn(1, 2, 2, 4, 4)
    centres = torch.arange(5.0)
    offset = centres[band].mean() - centres
    occupancy, flow = lift_bev(bev_logits, bev_flow, band, classes, offset)
    assert occupancy.shape == (1, 2, classes, 4, 4, 5) and flow.shape == (1, 2, 3, 4, 4, 5)
    up = upsample_to_grid(occupancy[0], (16, 16, 20), chunk_size=5, flow=flow[0])
    gmo = up.classes == 1
    assert set(up.classes.unique().tolist()) <= {0, 1}
    # never GMO outside the band's model voxels (full-resolution z 4..11); where every BEV cell
    # the interpolation reads is GMO, the column fills them exactly
    columns = gmo.any(-1)
    assert not gmo[..., :4].any() and not gmo[..., 12:].any()
    assert gmo[0, 6:10, 6:10, 4:12].all() and gmo[1, 0:2, 0:2, 4:12].all()
    # in x, y the footprint is the BEV cells', up to where trilinear interpolation crosses over
    assert not columns[0, :3].any() and not columns[0, 13:].any() and not columns[0, :, :3].any()
    assert not columns[0, :, 13:].any()
    assert columns[1, 0:3, 0:3].all() and not columns[1, 6:].any() and not columns[1, :, 6:].any()
    assert torch.equal(flow[0, :, :2], bev_flow[0, ..., None].expand(-1, -1, -1, -1, 5))
    # z flow points at the band centre (model-voxel index 1.5)
    assert flow[0, 0, 2, 0, 0].tolist() == pytest.approx([1.5, 0.5, -0.5, -1.5, -2.5])


@pytest.mark.parametrize("task, gmo_classes", [(1, "one"), (3, "one"), (1, "eight"), (3, "eight")])
def test_powerbev_contract_and_bev_loss(task, gmo_classes):
    cfg = tiny("bev_ocfnet", f"task={task}", f"data.gmo_classes={gmo_classes}").model
    categories = 8 if gmo_classes == "eight" else 1
    torch.manual_seed(0)
    model = build_model(cfg)
    batch = random_batch(cfg)
    out = model(batch)
    grid = cfg.voxel_grid().shape
    assert out["occupancy_logits"].shape == (2, cfg.num_output_frames, cfg.num_classes, *grid)
    assert out["flow"].shape == (2, cfg.num_output_frames, 3, *grid)
    assert out["bev_logits"].shape == (2, cfg.num_output_frames, 1 + categories, *grid[:2])
    predicted = out["occupancy_logits"].argmax(2)
    assert not (predicted == categories + 1).any()  # GSO
    assert not ((predicted >= 1) & ~torch.as_tensor(height_band(cfg))).any()
    assert torch.equal(predicted.amax(-1), out["bev_logits"].argmax(2)[..., None].amax(-1))  # band columns: BEV's class
    losses = build_loss(cfg)(out, batch)
    labels, flow, mask = bev_targets(batch["labels"], batch["flow"], batch["flow_mask"], categories)
    reference = OCFNetLoss(cfg.loss, cfg.depth_bins)
    occupancy = reference.occupancy_loss(out["bev_logits"][..., None], labels[..., None])
    flow_term = reference.flow_loss(out["bev_flow"][..., None], flow[..., None], mask[..., None])
    assert float(losses["total"]) == pytest.approx(float((0.5 * occupancy + 0.05 * flow_term).mean()), rel=1e-5)
    assert float(losses["depth"]) == 0.0
    losses["total"].backward()
    assert model.image_encoder.trunk.features[0][0].weight.grad.abs().sum() > 0
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


# --------------------------------------------------------------------------- end to end
# The initial class frequencies make a barely trained model predict a little GMO (so the checks
# bite) but not so much that instance extraction of a random forecast dominates the test's time.
@pytest.mark.parametrize(
    "name,task,prior", [("static_world", 3, "[0.75, 0.2, 0.05]"), ("bev_ocfnet", 1, "[0.6, 0.36, 0.04]")]
)
def test_train_predict_eval_on_the_synthetic_world(small_built_world, tmp_path, name, task, prior):
    from cam4docc.engine.evaluate import evaluate
    from cam4docc.engine.predict import predict
    from cam4docc.engine.train import train

    config = tiny(name, f"task={task}", f"model.occupancy_prior={prior}", "trainer.max_steps=2", "data.workers=0",
                  "trainer.accelerator=cpu", "trainer.progress_bar=false", "trainer.limit_val_batches=0")
    trained = train(config, small_built_world, tmp_path / "run")
    assert trained["status"] == "finished" and trained["global_step"] == 2
    assert np.isfinite(trained["metrics"]["train/total"])
    predicted = predict(trained["checkpoint"], str(small_built_world), str(tmp_path / "pred"), workers=0)
    val = io.list_sequences(small_built_world, "val")
    assert predicted["sequences"] == len(val) > 0
    index = io.read_index(small_built_world)
    gmo_seen = 0
    for sequence_id in val:
        forecast = io.read_prediction(tmp_path / "pred", sequence_id)
        occupancy = forecast["occupancy"]
        assert occupancy.shape == (index.num_future + 1, *index.grid.shape) and "instances" in forecast
        assert set(np.unique(occupancy).tolist()) <= set(range(config.model.num_classes))
        assert not forecast["instances"][occupancy != io.GMO].any()
        gmo_seen += int((occupancy == io.GMO).sum())
        if name == "static_world":
            for t in range(1, occupancy.shape[0]):
                assert np.array_equal(occupancy[t], occupancy[0])
            assert all(not np.any(f) for _, f in forecast["flow"])
        else:
            z = index.grid.lower[2] + (np.nonzero(occupancy == io.GMO)[3] + 0.5) * index.grid.voxel_size
            assert ((z > -1.8) & (z < -0.2)).all()  # the tiny band: the model voxel [-1.8, -0.2) m
            assert not (occupancy == io.GSO).any()
    assert gmo_seen > 0
    result = evaluate(small_built_world, tmp_path / "pred", task, vpq=True, split="val", progress=False)
    assert result["sequences"] == len(val) and 0.0 <= result["VPQ"] <= 100.0
    assert 0.0 <= result["IoU_c"]["GMO"] <= 100.0
