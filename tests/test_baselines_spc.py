"""SPC baseline: its parts against slow references, the staged training (only the stage's part
learns), ``init_from``, and the four stages trained a few steps each on the synthetic world,
then ``predict`` + ``evaluate`` on the written forecast."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from test_engine import single_thread  # noqa: F401  (autouse fixture)

from cam4docc import geometry, io
from cam4docc.config import ConfigError
from cam4docc.models import build_loss, build_model, load_model_config
from cam4docc.models.baselines.spc import STAGE_PARTS
from cam4docc.models.baselines.spc_parts import (
    chamfer_distance,
    points_to_range_image,
    range_image_to_points,
    voxelise,
)
from cam4docc.models.losses import label_points

CAMERAS = ("CAM_FRONT", "CAM_BACK")
SMALL = [
    "model.name=spc", "model.image_size=[16, 32]", f"model.cameras={list(CAMERAS)}", "model.num_past=1",
    "model.num_future=2", "model.feature_stride=8", "model.voxel_factor=4", "model.grid.lower=[-6.4, -6.4, -1.6]",
    "model.grid.upper=[6.4, 6.4, 1.6]", "model.depth_bins=[1.0, 9.0, 1.0]", "model.spc.range_image=[8, 32]",
    "model.spc.forecast_channels=4", "model.spc.segment_channels=4", "model.spc.max_range=10.0",
    "model.spc.chamfer_points=64",
]


def small_config(*overrides: str, task_classes: int = 3):
    return load_model_config("tiny", [*SMALL, f"model.num_classes={task_classes}", *overrides])


def random_batch(cfg, batch_size: int = 2, seed: int = 0) -> dict:
    """A batch of the CONTRACT's shapes: cameras looking along +x and -x from 1.5 m up."""
    g = torch.Generator().manual_seed(seed)
    t, n = cfg.num_input_frames, len(cfg.cameras)
    height, width = cfg.image_size
    intrinsics = torch.tensor([[20.0, 0, width / 2], [0, 20.0, height / 2], [0, 0, 1]])
    camera_to_lidar = []
    for yaw in (0.0, np.pi)[:n]:
        # camera z forward -> lidar x, camera x right -> lidar -y, camera y down -> lidar -z
        base = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
        camera_to_lidar.append(geometry.make_transform(geometry.yaw_to_matrix(yaw) @ base, [0, 0, 0.5]))
    lidar_from_camera = torch.tensor(np.stack(camera_to_lidar), dtype=torch.float32)
    labels = torch.randint(
        0, cfg.num_classes, (batch_size, cfg.num_output_frames, *cfg.voxel_grid().shape), generator=g
    )
    labels[:, :, 0] = 255
    return {
        "images": torch.randn(batch_size, t, n, 3, height, width, generator=g),
        "intrinsics": intrinsics.expand(batch_size, t, n, 3, 3).clone(),
        "lidar_from_camera": lidar_from_camera.expand(batch_size, t, n, 4, 4).clone(),
        "present_from_lidar": torch.eye(4).expand(batch_size, t, 4, 4).clone(),
        "relative_pose": torch.zeros(batch_size, t, 6),
        "depth": torch.rand(batch_size, n, height, width, generator=g) * 8 + 1,
        "labels": labels,
        "sequence_id": [f"s{i}" for i in range(batch_size)],
    }


# ---------------------------------------------------------------------------- parts
def test_chamfer_matches_brute_force_and_is_zero_for_empty_sets():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(3, 7, 3)), rng.normal(size=(3, 5, 3))
    a_valid, b_valid = rng.random((3, 7)) > 0.3, rng.random((3, 5)) > 0.3
    a_valid[2] = False  # an empty forecast
    got = chamfer_distance(*(torch.tensor(x) for x in (a, a_valid, b, b_valid)))
    for i in range(3):
        pa, pb = a[i][a_valid[i]], b[i][b_valid[i]]
        if len(pa) == 0 or len(pb) == 0:
            expected = 0.0
        else:
            d = ((pa[:, None] - pb[None]) ** 2).sum(-1)
            expected = d.min(1).mean() + d.min(0).mean()
        assert float(got[i]) == pytest.approx(expected, rel=1e-5, abs=1e-6)
    assert torch.isfinite(got).all()


def test_range_image_keeps_the_nearest_point_and_round_trips():
    shape, fov = (4, 16), (-30.0, 30.0)
    rng = np.random.default_rng(1)
    points = torch.tensor(rng.uniform(-8, 8, size=(2, 300, 3)), dtype=torch.float32)
    valid = torch.tensor(rng.random((2, 300)) > 0.2)
    image = points_to_range_image(points, valid, shape, fov, max_range=9.0)
    row, column, distance, inside = geometry.torch_range_image_pixels(points, shape, fov)
    expected = np.zeros((2, *shape))
    for b, p in itertools.product(range(2), range(300)):  # slow reference: nearest per pixel
        if valid[b, p] and inside[b, p] and distance[b, p] <= 9.0:
            r, c, d = int(row[b, p]), int(column[b, p]), float(distance[b, p])
            expected[b, r, c] = d if expected[b, r, c] == 0 else min(expected[b, r, c], d)
    np.testing.assert_allclose(image.numpy(), expected, rtol=1e-6)
    back = points_to_range_image(
        range_image_to_points(image, fov).flatten(1, 2), (image > 0).flatten(1), shape, fov, 9.0
    )
    np.testing.assert_allclose(back.numpy(), image.numpy(), rtol=1e-5)


def test_voxelise_takes_the_majority_of_occupied_points_and_label_points_ignores_outside():
    grid = geometry.VoxelGrid((0, 0, 0), (2, 2, 1), 1.0)  # 2 x 2 x 1
    points = torch.tensor([[[[0.5, 0.5, 0.5], [0.2, 0.4, 0.1], [0.6, 0.6, 0.6], [1.5, 0.5, 0.5],
                             [1.5, 1.5, 0.5], [5.0, 0.0, 0.0]]]])
    classes = torch.tensor([[[2, 2, 1, 1, 0, 1]]])  # voxel (0,0): 2 votes GSO, 1 GMO; (1,1): free point
    logits = voxelise(points, classes, grid, 3)
    assert logits.shape == (1, 1, 3, 2, 2, 1)
    assert logits.argmax(2)[0, 0, :, :, 0].tolist() == [[2, 0], [1, 0]]
    assert torch.equal(logits.sum(2), torch.ones(1, 1, 2, 2, 1))  # one-hot everywhere
    empty = voxelise(points[:, :, :0], classes[:, :, :0], grid, 3)
    assert bool((empty.argmax(2) == 0).all())
    labels = torch.tensor([7, 8, 9, 10]).view(1, 1, 2, 2, 1)  # voxel (i, j) -> 7 + 2 i + j
    valid = torch.tensor([[[True, True, True, True, False, True]]])
    assert label_points(points, valid, labels, grid).tolist() == [[[7, 7, 7, 9, 255, 255]]]


# ---------------------------------------------------------------------------- model
@pytest.mark.parametrize("classes", [3, 10])  # task 3: one GMO class, or the eight categories
def test_outputs_follow_the_contract_and_voxelise_the_segmented_points(classes):
    cfg = small_config(f"model.loss.class_weights={[1.0] * classes}", "model.occupancy_prior=null",
                       task_classes=classes)
    model = build_model(cfg).eval()
    batch = random_batch(cfg)
    with torch.no_grad():
        out = model(batch)
    b, frames, grid = 2, cfg.num_output_frames, cfg.voxel_grid()
    assert out["occupancy_logits"].shape == (b, frames, cfg.num_classes, *grid.shape)
    assert out["flow"].shape == (b, frames, 3, *grid.shape) and not out["flow"].any()
    assert out["depth_logits"].shape == (b, len(CAMERAS), cfg.num_depth_bins, *cfg.feature_size)
    assert out["range_forecast"].shape == out["mask_logits"].shape == (b, cfg.num_future, 8, 32)
    assert torch.equal(out["occupancy_logits"].sum(2), torch.ones(b, frames, *grid.shape))
    # the voxels are exactly those of the segmented points' voxelisation
    classes = torch.where(out["segment_valid"], out["segment_logits"].argmax(2), 0)
    again = voxelise(out["segment_points"].flatten(2, 3), classes.flatten(2), grid, cfg.num_classes)
    assert torch.equal(again, out["occupancy_logits"])
    # present pseudo points lie on the camera rays at the expected depth (in [1, 9] m from 0.5 m up)
    points, _ = model.pseudo_points(batch)
    distance = torch.linalg.vector_norm(points - torch.tensor([0, 0, 0.5]), dim=-1)
    assert bool(((distance >= 1.0) & (distance <= 9.0 * 1.5)).all())


@pytest.mark.parametrize("stage", list(STAGE_PARTS))
def test_each_stage_trains_only_its_part(stage):
    cfg = small_config(f"model.spc.stage={stage}")
    model, loss = build_model(cfg).train(), build_loss(cfg)
    batch = random_batch(cfg)
    losses = loss(model(batch), batch)
    assert torch.isfinite(losses["total"]) and float(losses["total"].detach()) > 0
    losses["total"].backward()
    for name, part in model.named_children():
        grads = [p.grad for p in part.parameters()]
        if name in STAGE_PARTS[stage]:
            assert part.training and any(g is not None and g.abs().sum() > 0 for g in grads), name
        else:
            assert not part.training and all(g is None for g in grads), name


def test_zero_targets_give_finite_zero_terms():
    cfg = small_config("model.spc.stage=forecast_chamfer", task_classes=2)
    model, loss = build_model(cfg).train(), build_loss(cfg)
    batch = random_batch(cfg)
    batch["labels"] = torch.zeros_like(batch["labels"])  # an empty world: no target points
    losses = loss(model(batch), batch)
    assert float(losses["chamfer"]) == 0 and float(losses["range"]) == 0 and torch.isfinite(losses["total"])
    segment = build_loss(small_config("model.spc.stage=segment", task_classes=2))
    batch["labels"] = torch.full_like(batch["labels"], 255)  # every point ignored
    assert float(segment(model(batch), batch)["total"]) == 0


def test_init_from_loads_the_previous_stage_at_the_first_training_forward(tmp_path):
    first = build_model(small_config())
    torch.save({"state_dict": {f"model.{k}": v for k, v in first.state_dict().items()}}, tmp_path / "depth.ckpt")
    cfg = small_config("model.spc.stage=forecast_range", f"model.spc.init_from={tmp_path / 'depth.ckpt'}")
    second = build_model(cfg)
    batch = random_batch(cfg)
    second.eval()(batch)  # prediction never loads (nor needs) the file
    assert not torch.equal(second.depth_net.depth.weight, first.depth_net.depth.weight)
    second.train()(batch)
    assert torch.equal(second.depth_net.depth.weight, first.depth_net.depth.weight) and bool(second.initialised)
    missing = build_model(small_config("model.spc.stage=segment", f"model.spc.init_from={tmp_path / 'nope.ckpt'}"))
    with pytest.raises(ConfigError, match="nope.ckpt"):
        missing.train()(batch)
    with pytest.raises(ConfigError, match="model.spc.stage"):
        small_config("model.spc.stage=pcpnet")


# ---------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def built_mini(mini_world, tmp_path_factory):
    from cam4docc.builder.config import BuildConfig
    from cam4docc.builder.runner import run_build
    from cam4docc.config import GridConfig
    from cam4docc.sources.nuscenes import NuScenesSource

    out = tmp_path_factory.mktemp("built_spc")
    grid = GridConfig((-25.6, -25.6, -5.0), (25.6, 25.6, 3.0), 0.2)  # a quarter of the area: faster
    run_build(NuScenesSource(mini_world.dataroot, mini_world.version, mini_world.occupancy_root), out,
              BuildConfig(grid=grid), workers=1, progress=False)
    return out


def test_stages_train_in_order_on_the_synthetic_world_and_predict(built_mini, tmp_path):
    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.evaluate import evaluate
    from cam4docc.engine.predict import predict
    from cam4docc.engine.train import train

    previous = None
    for stage in STAGE_PARTS:
        config = load_experiment("baselines/spc", [
            "task=3", f"model.spc.stage={stage}", "model.image_size=[32, 64]", "model.spc.range_image=[8, 64]",
            "model.spc.chamfer_points=128", "data.workers=0", "data.augment=false", "trainer.max_epochs=1",
            "trainer.max_steps=1", "trainer.accelerator=cpu", "trainer.devices=1", "trainer.progress_bar=false",
            "trainer.log_every_n_steps=1", "trainer.precise_bn_batches=0",
            *([f"model.spc.init_from={previous}"] if previous else []),
        ])
        result = train(config, built_mini, tmp_path / stage)
        assert result["status"] == "finished" and result["global_step"] == 1, (stage, result)
        assert np.isfinite(result["metrics"]["train/total"])
        previous = result["checkpoint"]
    predict(previous, str(built_mini), str(tmp_path / "pred"), split="val", workers=0, with_flow=False,
            max_sequences=1)
    sequence_id = io.list_sequences(built_mini, "val")[0]
    shape = io.read_index(built_mini).grid.shape
    occupancy = io.read_prediction(tmp_path / "pred", sequence_id)["occupancy"]
    assert occupancy.shape == (3 + 2, *shape) and set(np.unique(occupancy)) <= {0, 1, 2}
    scores = evaluate(built_mini, tmp_path / "pred", 3, split="val", allow_missing=True, progress=False)
    assert scores["sequences"] >= 1 and set(scores["IoU_c"]) >= {"GMO", "GSO", "mean"}


def test_random_subset_keeps_only_valid_points_and_all_of_them_when_few():
    from cam4docc.models.baselines.spc import random_subset

    valid = torch.zeros(3, 50, dtype=torch.bool)
    valid[0, :5] = True  # fewer than k: all kept
    valid[1] = True  # more than k: k distinct ones
    chosen_valid, chosen = random_subset(valid, 10)
    assert chosen.shape == (3, 10)
    assert sorted(chosen[0][chosen_valid[0]].tolist()) == list(range(5))
    assert bool(chosen_valid[1].all()) and len(set(chosen[1].tolist())) == 10
    assert not chosen_valid[2].any()


def test_bf16_autocast_keeps_ranges_and_points_in_float32():
    cfg = small_config("model.spc.stage=forecast_chamfer")
    model, loss = build_model(cfg).train(), build_loss(cfg)
    batch = random_batch(cfg)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(batch)
        losses = loss(out, batch)
    assert out["range_forecast"].dtype == out["segment_points"].dtype == torch.float32
    assert all(torch.isfinite(v) for v in losses.values())
