"""The Occ3D occupancy-input forecaster: its inputs, its start at the base forecast, a short
training run and its forecasts scored by ``evaluate_occ3d``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from occ3d_world import build_occ3d_root

from cam4docc import occ3d
from cam4docc.data.occ3d import UNKNOWN, window_inputs
from cam4docc.engine.eval_occ3d import evaluate_occ3d
from cam4docc.engine.train_occ3d import forecast_window, train_forecaster, write_forecasts
from cam4docc.io.occ3d import move_to_frame, read_forecast
from cam4docc.models.occ3d_forecaster import Occ3DForecaster


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    world, built = (tmp_path_factory.mktemp(f"occ3d_forecaster_{kind}") for kind in ("world", "built"))
    return build_occ3d_root(world, built, frames=12)


def test_inputs_are_the_past_in_each_future_frame(root):
    sid = root.sequences()[0]
    items = window_inputs(root, sid)
    tokens = root.frame_tokens(sid)
    present = root.frame(tokens[4]).semantics
    assert len(items) == 6 and items[0]["frames"].shape == (6, *occ3d.SHAPE)
    assert [round(item["horizon"], 2) for item in items] == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    last = items[-1]
    moved = move_to_frame(present, root.target_from_frame(tokens[10], tokens[4]), fill=UNKNOWN)
    assert np.array_equal(last["frames"][4], moved) and np.array_equal(last["frames"][5], present)
    known = moved != UNKNOWN
    assert 0 < known.mean() < 1  # the ego drove on: part of frame 10 lies outside the present grid
    assert np.array_equal(last["base"][known], moved[known]) and np.array_equal(last["base"][~known], present[~known])
    assert np.array_equal(last["target"], root.frame(tokens[10]).semantics)


def test_objects_move_on_at_the_velocity_they_showed():
    from cam4docc.data.occ3d import extrapolate, object_motions

    previous = np.full(occ3d.SHAPE, occ3d.FREE, np.uint8)
    previous[:, :, 0] = 11  # the road, static
    present = previous.copy()
    previous[50:55, 50:53, 1:4] = present[53:58, 50:53, 1:4] = 4  # a car: 3 cells (1.2 m) along x
    previous[100:102, 100:102, 1:5] = present[100:102, 100:102, 1:5] = 7  # a pedestrian standing
    present[150:153, 20:23, 1:3] = 2  # a bicycle that was not there: nothing to match
    motions = object_motions(previous, present)
    assert sorted((len(v[0]), *np.round(d, 3)) for v, d in motions) == [(16, 0.0, 0.0), (45, 3.0, 0.0)]
    ahead = extrapolate(present, motions, 2.0)  # two intervals on: 6 cells from the present
    car = np.argwhere(ahead == 4)
    assert car[:, 0].min() == 59 and car[:, 0].max() == 63 and len(car) == 45 and (ahead[53:58, 50:53, 1:4] != 4).all()
    assert (ahead == 7).sum() == 16 and (ahead == 2).sum() == 18 and (ahead[:, :, 0] == 11).all()
    far = present.copy()
    far[53:58, 50:53, 1:4], far[90:95, 50:53, 1:4] = occ3d.FREE, 4  # 40 cells = 16 m in 0.5 s: not matched
    assert all(len(v[0]) != 45 for v, _ in object_motions(previous, far))


def test_the_extrapolated_base_moves_what_moved(root):
    sid = root.sequences()[0]
    static = window_inputs(root, sid, with_target=False)
    moving = window_inputs(root, sid, with_target=False, base="extrapolated")
    for a, b in zip(static, moving):
        assert np.array_equal(a["frames"], b["frames"])
        changed = a["base"] != b["base"]
        assert changed.any()  # the world's cars drive on
        moved = np.isin(a["base"][changed], occ3d.MOVABLE_CLASSES) | np.isin(b["base"][changed], occ3d.MOVABLE_CLASSES)
        assert moved.all()  # only movable objects (and what they uncover) change
    with pytest.raises(ValueError, match="base 'boxes'"):
        window_inputs(root, sid, base="boxes")


@pytest.mark.parametrize("levels", [2, 3])
def test_an_untrained_forecaster_forecasts_its_base(root, levels):
    torch.manual_seed(0)
    model = Occ3DForecaster(levels=levels)
    sid = root.sequences()[0]
    forecast = forecast_window(model, root, sid)
    bases = np.stack([item["base"] for item in window_inputs(root, sid, with_target=False, base="extrapolated")])
    assert forecast.dtype == np.uint8 and np.array_equal(forecast, bases)


def test_training_runs_and_its_forecasts_are_scored(root, tmp_path):
    model, log = train_forecaster(root, minutes=5, max_steps=4, crop=32, cache=2)
    assert log["steps"] == 4 and all(np.isfinite(log["losses"]))
    assert model.head.weight.abs().sum() > 0  # it moved off its zero start
    assert write_forecasts(model, root, tmp_path / "pred", split=None) == len(root.sequences())
    sid = root.sequences()[0]
    assert read_forecast(tmp_path / "pred" / f"{sid}.npz", 6).shape == (6, *occ3d.SHAPE)
    results = evaluate_occ3d(root, {"learned": str(tmp_path / "pred")}, None, progress=False)
    assert results["learned"]["windows"] == len(root.sequences()) and results["learned"]["mIoU"]["mean"] > 0


def test_the_loss_weighs_rare_labels_up_and_crops_find_the_objects(root):
    from cam4docc.engine.train_occ3d import _crop_corner, label_weights

    weights = label_weights(root, root.sequences())
    assert weights.shape == (occ3d.NUM_LABELS,) and weights.dtype == np.float32
    assert weights.argmin() == occ3d.FREE and 1.3 < weights[occ3d.FREE] < 1.5  # f ~ 0.9: 1 / ln(2.1) = 1.35
    assert weights.max() <= 1 / np.log(1.2) + 1e-5  # 5.48: a label never seen
    item = window_inputs(root, root.sequences()[0])[0]
    rng = np.random.default_rng(0)
    for _ in range(5):
        x0, y0 = _crop_corner(item, 32, rng, object_share=1.0)
        patch = item["target"][x0:x0 + 32, y0:y0 + 32]
        near = np.isin(patch, occ3d.MOVABLE_CLASSES) | np.isin(item["base"][x0:x0 + 32, y0:y0 + 32],
                                                              occ3d.MOVABLE_CLASSES)
        assert 0 <= x0 <= 200 - 32 and 0 <= y0 <= 200 - 32 and near.any()


def test_a_zoo_entry_round_trips_and_stays_out_of_the_cam4docc_entries(root, tmp_path):
    from cam4docc import zoo
    from cam4docc.zoo.occ3d import ENTRY, load_forecaster, save_forecaster

    model, log = train_forecaster(root, minutes=5, max_steps=2, crop=32, cache=1, width=8)
    provenance = {"command": "test", "world": {"seed": 0}, "steps": log["steps"], "minutes": 0.0, "train": {}}
    saved = save_forecaster(model, provenance, zoo_dir=tmp_path)
    assert saved.provenance["protocol"] == "occ3d" and saved.provenance["config"]["width"] == 8
    assert zoo.list_entries(tmp_path) == []  # the Cam4DOcc entries (demo rows, ExperimentConfig) do not see it
    entry, loaded = load_forecaster(zoo_dir=tmp_path)
    assert entry.name == ENTRY and not loaded.training
    sid = root.sequences()[0]
    half = Occ3DForecaster(**model.options)  # the saved weights are float16: compare with the rounded model
    half.load_state_dict({k: v.half().float() if v.is_floating_point() else v for k, v in model.state_dict().items()})
    assert np.array_equal(forecast_window(loaded, root, sid), forecast_window(half, root, sid))
    with pytest.raises(zoo.ZooError, match="no zoo entry 'occ3d-forecaster'"):
        load_forecaster(zoo_dir=tmp_path / "empty")


def test_the_shipped_occ3d_entry_loads_and_is_small():
    from cam4docc import zoo
    from cam4docc.zoo.occ3d import ENTRY, PROTOCOL, load_forecaster

    if ENTRY not in {e.name for e in zoo.list_entries(protocol=PROTOCOL)}:
        pytest.skip("no Occ3D zoo entry shipped (benchmarks/bench_occ3d.py --save-zoo writes it)")
    entry, model = load_forecaster()
    for key in ("command", "commit", "world", "steps", "minutes", "machine", "train"):
        assert key in entry.provenance, key
    assert entry.provenance["world"]["seed"] != 0  # not the demo's default world: its zoo row is unseen data
    assert entry.weights.stat().st_size < 2 * 1024 * 1024 and zoo.zoo_bytes() <= zoo.MAX_ZOO_BYTES


@pytest.mark.parametrize("mask", ["none", "camera"])
def test_occworld_metric_agrees_on_the_learned_forecast(root, mask):
    """OccWorld's own ``multi_step_MeanIou`` (from its mirror) on the zoo forecaster's forecast of
    one window: every line it logs and both averages equal ours (one window: their per-class
    torch loop takes ~10 s a window on the CPU)."""
    from reference import occworld_harness
    from test_occ3d_metric import our_lines

    from cam4docc.metrics.occ3d import Occ3DForecastIoU
    from cam4docc.zoo import ZooError
    from cam4docc.zoo.occ3d import load_forecaster

    reason = occworld_harness.missing_mirror()
    if reason:
        pytest.skip(reason)
    try:
        _, model = load_forecaster()
    except ZooError as error:
        pytest.skip(f"no Occ3D zoo entry: {error}")
    sid = root.sequences()[0]
    truth, forecast = root.future(sid), forecast_window(model, root, sid)
    scored = truth.mask_camera if mask == "camera" else None
    theirs = occworld_harness.occworld_scores([(truth.semantics, forecast, scored)])
    metric = Occ3DForecastIoU(mask=mask)
    metric.update(truth.semantics, forecast, scored)
    ours = metric.compute()
    assert our_lines(ours) == theirs["lines"]
    assert f"{ours['mIoU']['mean']:.2f}" == f"{theirs['mIoU_avg']:.2f}"
    assert f"{ours['IoU']['mean']:.2f}" == f"{theirs['IoU_avg']:.2f}"
