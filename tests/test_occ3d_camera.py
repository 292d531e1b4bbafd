"""The Occ3D protocol's camera track: camera batches of an Occ3D root in OCFNet's contract (frames
against the ego poses), the label mapping and decoding, a short training run, its forecasts
through ``cam4docc predict --protocol occ3d`` and ``cam4docc eval --protocol occ3d``, and the zoo entry."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from occ3d_world import build_occ3d_root

from cam4docc import geometry as geo
from cam4docc import occ3d
from cam4docc.cli import main
from cam4docc.data.config import DataConfig, DataError
from cam4docc.data.occ3d_camera import (
    UNKNOWN,
    Occ3DCameraDataset,
    coarsen_classes,
    decode_classes,
    present_targets,
    to_model_ids,
    to_occ3d_labels,
)
from cam4docc.engine.eval_occ3d import evaluate_occ3d
from cam4docc.engine.predict_occ3d_camera import load_camera_checkpoint, to_protocol_frames
from cam4docc.engine.train_occ3d_camera import load_camera_config, train_camera
from cam4docc.io.occ3d import forecast_path, read_forecast, write_forecast

#: A CPU-quick camera model: the preset at small images.
#: (The test world's one scene is built into val.)
SMALL = ["model.image_size=[44,80]", "train.max_minutes=null", "train.max_steps=2", "train.precise_bn_batches=1",
         "data.augment=false", "train.split=val"]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    world, built = (tmp_path_factory.mktemp(f"occ3d_camera_{kind}") for kind in ("world", "built"))
    return build_occ3d_root(world, built, frames=12)


def spec_of(config):
    return config.input_spec()


def test_labels_map_to_model_classes_and_back():
    labels = np.array([0, 4, 11, 16, 17, 255], np.uint8)
    assert to_model_ids(labels).tolist() == [1, 5, 12, 17, 0, 255]  # free is the model's class 0
    assert to_occ3d_labels(np.arange(18)).tolist() == [17, *range(17)]
    assert np.array_equal(to_occ3d_labels(to_model_ids(np.arange(18))), np.arange(18))
    classes = np.zeros(occ3d.SHAPE, np.uint8)
    classes[0:2, 0, 0] = 5  # two car voxels in block (0, 0, 0): a car block (the occupied rule)
    classes[8, 8, 8] = 12  # one road voxel beside free ones: too little to say (unknown)
    classes[4:8, 4:8, 4:8] = 255  # a block of unknown voxels
    coarse = coarsen_classes(classes, 4)
    assert coarse.shape == (50, 50, 4) and coarse[0, 0, 0] == 5 and coarse[2, 2, 2] == UNKNOWN
    assert coarse[1, 1, 1] == UNKNOWN and (coarse == 0).sum() == coarse.size - 3


def test_decoding_keeps_the_layers_a_class_fills():
    profile = np.zeros((18, 16), np.float32)
    profile[12, 2] = 0.9  # the road fills layer 2 of the first block layer
    profile[5, :4] = [0.2, 0.6, 0.7, 0.55]  # a car most of it
    classes = np.zeros((50, 50, 4), np.uint8)
    classes[3, 3, 0], classes[4, 4, 0], classes[5, 5, 1] = 12, 5, 7
    full = decode_classes(classes, 4, profile)
    assert full.shape == occ3d.SHAPE
    assert np.argwhere(full[12:16, 12:16] == 12)[:, 2].tolist() == [2] * 16
    assert sorted(set(np.argwhere(full[16:20, 16:20] == 5)[:, 2].tolist())) == [1, 2, 3]
    assert (full[20:24, 20:24, 4:8] == 7).all()  # never seen at that height: the whole block
    assert np.array_equal(decode_classes(classes, 4), classes.repeat(4, 0).repeat(4, 1).repeat(4, 2))


def test_batches_are_in_the_present_ego_frame(root):
    config = load_camera_config(overrides=SMALL)
    dataset = Occ3DCameraDataset(root, None, spec_of(config), DataConfig(augment=False))
    sid = dataset.sequence_ids[0]
    item = dataset[0]
    tokens = root.frame_tokens(sid)
    present = tokens[4]
    assert item["images"].shape == (5, 6, 3, 44, 80) and item["labels"].shape == (7, 50, 50, 4)
    assert item["depth"].shape == (6, 44, 80) and (item["depth"] > 0).float().mean() > 0.01  # LiDAR reached
    assert not item["flow_mask"].any() and not item["flow"].any()
    global_from = {t: root.global_from_ego(t) for t in tokens}
    for t, token in enumerate(tokens[:5]):
        expected = geo.invert_transform(global_from[present]) @ global_from[token]
        assert np.allclose(item["present_from_lidar"][t].numpy(), expected, atol=1e-5)
        camera = next(c for c in root.cameras(token) if c["channel"] == config.model.cameras[0])
        ego_from_camera = (geo.invert_transform(global_from[token]) @ np.asarray(camera["global_from_ego"])
                           @ np.asarray(camera["ego_from_camera"]))
        assert np.allclose(item["lidar_from_camera"][t, 0].numpy(), ego_from_camera, atol=1e-4)
    assert np.allclose(item["present_from_lidar"][4].numpy(), np.eye(4), atol=1e-6)
    # every occupied voxel of future frame 3, its centre carried into the present frame with the
    # ego poses, lies in a model voxel labelled occupied (or unknown) at t = 3
    frame = root.frame(tokens[7]).semantics
    index = np.argwhere(frame != occ3d.FREE)
    centres = np.asarray(occ3d.GRID.lower) + (index + 0.5) * occ3d.GRID.voxel_size
    points = geo.transform_points(geo.invert_transform(global_from[present]) @ global_from[tokens[7]], centres)
    coarse = occ3d.GRID.coarsen(4)
    cells = np.floor((points - np.asarray(coarse.lower)) / coarse.voxel_size).astype(int)
    inside = ((cells >= 0) & (cells < np.asarray(coarse.shape))).all(axis=1)
    looked_up = item["labels"][3].numpy()[tuple(cells[inside].T)]
    assert inside.mean() > 0.5 and (looked_up != 0).mean() > 0.97
    moved_wrongly = geo.transform_points(geo.invert_transform(global_from[tokens[7]]) @ global_from[present], centres)
    wrong = np.floor((moved_wrongly - np.asarray(coarse.lower)) / coarse.voxel_size).astype(int)
    wrong = wrong[((wrong >= 0) & (wrong < np.asarray(coarse.shape))).all(axis=1)]
    assert (item["labels"][3].numpy()[tuple(wrong.T)] != 0).mean() < (looked_up != 0).mean() - 0.05


def test_a_missing_camera_image_is_named(root, tmp_path):
    config = load_camera_config(overrides=SMALL)
    dataset = Occ3DCameraDataset(root, None, spec_of(config), DataConfig(augment=False))
    camera = next(c for c in root.cameras(root.frame_tokens(dataset.sequence_ids[0])[0])
                  if c["channel"] == config.model.cameras[0])
    dataset.dataroot = tmp_path  # nothing there
    with pytest.raises(DataError, match=camera["path"].split("/")[-1]):
        dataset[0]


def test_the_coarse_truth_scores_well_only_in_each_future_frame(root, tmp_path):
    """The truth at the model's resolution, decoded and moved into each future frame as the
    forecasts are, scores far above all-free; left in the present frame it scores lower."""
    from cam4docc.data.occ3d_camera import height_profile

    sequences = root.sequences(None)
    profile = height_profile(root, sequences, 4)
    for sid in sequences:
        classes = present_targets(root, sid, 6, 4)[1:]
        classes = np.where(classes == UNKNOWN, 0, classes).astype(np.uint8)
        write_forecast(forecast_path(tmp_path / "moved", sid), to_protocol_frames(classes, root, sid, 4, profile))
        unmoved = np.stack([to_occ3d_labels(decode_classes(step, 4, profile)) for step in classes])
        write_forecast(forecast_path(tmp_path / "unmoved", sid), unmoved)
    results = evaluate_occ3d(root, {"moved": str(tmp_path / "moved"), "unmoved": str(tmp_path / "unmoved")}, None,
                             progress=False)
    moved, unmoved = results["moved"], results["unmoved"]
    assert moved["mIoU"]["mean"] > 35 and moved["IoU"]["mean"] > 35  # seed 0: 48.8 / 58.9
    assert moved["mIoU"]["3s"] > unmoved["mIoU"]["3s"] + 10 and moved["IoU"]["3s"] > unmoved["IoU"]["3s"] + 6
    # (seed 0, at 3 s: 44.7 / 53.2 moved, 29.2 / 40.9 left in the present frame)


def test_train_predict_eval_end_to_end(root, tmp_path, capsys):
    config = load_camera_config(overrides=SMALL)
    model, profile, result = train_camera(config, root, tmp_path / "run")
    assert result["steps"] == 2 and result["depth_targets"] and len(result["class_weights"]) == 18
    assert profile.shape == (18, 16) and 0 <= profile.min() and profile.max() <= 1
    assert result["class_weights"][0] < min(result["class_weights"][1:])  # free is the commonest class
    checkpoint = tmp_path / "run" / "checkpoints" / "last.pt"
    loaded_config, loaded, loaded_profile = load_camera_checkpoint(checkpoint)
    assert loaded_config.model.loss.class_weights == tuple(result["class_weights"])
    assert np.allclose(loaded_profile, profile, atol=1e-4)
    for (name, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), name
    # resumed with a larger limit, it goes on from the checkpoint's step, with its class weights
    _, _, resumed = train_camera(load_camera_config(overrides=SMALL + ["train.max_steps=3", "train.class_balance=5"]),
                                 root, tmp_path / "run", resume=True)
    assert resumed["steps"] == 3 and resumed["class_weights"] == result["class_weights"]
    pred = tmp_path / "pred"
    assert main(["predict", "--protocol", "occ3d", "--ckpt", str(checkpoint), "--data", str(root.root),
                 "--out", str(pred), "--split", "all", "--device", "cpu"]) == 0
    sequences = root.sequences(None)
    forecast = read_forecast(forecast_path(pred, sequences[0]), 6)
    assert forecast.shape == (6, *occ3d.SHAPE) and forecast.max() <= occ3d.FREE
    summary = json.loads((pred / "result.json").read_text())  # the run's record beside its forecasts
    assert summary["windows"] == len(sequences) and summary["checkpoint"] == str(checkpoint)
    assert load_camera_config(pred / "config.yaml").model == loaded_config.model
    assert main(["eval", "--protocol", "occ3d", "--data", str(root.root), "--split", "all", "--pred",
                 f"camera={pred}", "--json", str(tmp_path / "scores.json")]) == 0
    scores = json.loads((tmp_path / "scores.json").read_text())
    assert "camera" in capsys.readouterr().out and json.dumps(scores).count("mIoU") >= 1


def test_bad_input_is_named(root, tmp_path, capsys):
    torch.save({"model": {}}, tmp_path / "not_one.pt")
    assert main(["predict", "--protocol", "occ3d", "--ckpt", str(tmp_path / "not_one.pt"), "--data", str(root.root),
                 "--out", str(tmp_path / "pred")]) == 2
    assert "not_one.pt" in capsys.readouterr().err
    assert main(["train", "--protocol", "occ3d", "--data", str(tmp_path / "nowhere"),
                 "--out", str(tmp_path / "r")]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert main(["train", "--protocol", "occ3d", "--data", str(root.root), "--out", str(tmp_path / "r"),
                 "model.num_classes=3"]) == 2
    assert "num_classes" in capsys.readouterr().err


def test_zoo_entry_saves_and_loads_strictly(root, tmp_path):
    from cam4docc import zoo
    from cam4docc.engine.predict_occ3d_camera import forecast_window
    from cam4docc.zoo.occ3d_camera import ENTRY, load_camera_entry, save_camera_entry

    config = load_camera_config(overrides=SMALL + ["train.max_steps=1"])
    train_camera(config, root, tmp_path / "run")
    entry = save_camera_entry(tmp_path / "run" / "checkpoints" / "last.pt", {"command": "test", "steps": 1},
                              zoo_dir=tmp_path / "zoo")
    assert entry.weights.stat().st_size < 8e6 and zoo.list_entries(tmp_path / "zoo") == []  # not a Cam4DOcc entry
    _, loaded_config, model, profile = load_camera_entry(ENTRY, tmp_path / "zoo")
    dataset = Occ3DCameraDataset(root, None, loaded_config.input_spec(), DataConfig(augment=False))
    forecast = forecast_window(model, dataset, 0, profile)
    assert forecast.shape == (6, *occ3d.SHAPE) and forecast.dtype == np.uint8 and forecast.max() <= occ3d.FREE
    state = torch.load(entry.weights, weights_only=True)
    state[next(iter(state))] = torch.zeros(1)
    torch.save(state, entry.weights)
    with pytest.raises(zoo.ZooError, match=ENTRY):
        load_camera_entry(ENTRY, tmp_path / "zoo")


def test_the_shipped_zoo_entries_forecast(root):
    from cam4docc.engine.predict_occ3d_camera import forecast_window
    from cam4docc.zoo.occ3d_camera import ENTRIES, camera_entries, load_camera_entry

    entries = camera_entries()
    if not entries:
        pytest.skip("no shipped camera-track zoo entry")
    assert {entry.name for entry in entries} <= {name for name, _ in ENTRIES.values()}
    for listed in entries:
        entry, config, model, profile = load_camera_entry(listed.name)
        assert entry.provenance["world"]["seed"] != 0 and entry.weights.stat().st_size < 8e6  # the demo's is unseen
        dataset = Occ3DCameraDataset(root, None, config.input_spec(), DataConfig(augment=False))
        forecast = forecast_window(model, dataset, 0, profile)
        assert forecast.shape == (6, *occ3d.SHAPE) and len(np.unique(forecast)) >= 3, entry.name  # not one class
