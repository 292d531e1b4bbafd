"""PowerBEV's own BEV task without the mirrors: the BEV ground truth drawn from built boxes
(``io.bev``), its metrics (``metrics.bev``), and train -> predict (its BEV files) -> ``cam4docc
eval --protocol bev`` on the synthetic world."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cam4docc import geometry, io
from cam4docc.io import bev
from cam4docc.metrics.bev import BEVIoU, BEVPanoptic

LONG = ((-50.0, 50.0, 0.5), (-50.0, 50.0, 0.5))


def _meta(instances, global_from_lidar=None, ego_from_lidar=None) -> io.SequenceMeta:
    pose = np.eye(4) if global_from_lidar is None else global_from_lidar
    frames = [io.FrameMeta(t, f"s{t}", t, f"l{t}", "x", pose.tolist(), np.eye(4).tolist(), [],
                           None if ego_from_lidar is None else ego_from_lidar.tolist()) for t in range(-2, 5)]
    return io.SequenceMeta("seq", "val", "scene", "scene-0", frames, instances)


def _instance(ident, boxes, category="vehicle.car"):
    """``boxes``: {t: (x, y)} centres of a 2 m wide, 4 m long box along x (present LiDAR frame)."""
    stored = [{"t": t, "centre": [x, y, 0.0], "size": [2.0, 4.0, 1.5], "rotation": [1.0, 0.0, 0.0, 0.0]}
              for t, (x, y) in boxes.items()]
    return io.InstanceMeta(ident, f"tok{ident}", category, "car", min(boxes), max(boxes), stored)


def test_a_box_footprint_is_drawn_as_powerbev_rounds_its_corners():
    meta = _meta([_instance(1, {t: (10.0, 0.0) for t in range(-2, 5)})])
    ids = bev.bev_labels(meta, *LONG, "nuscenes", np.eye(4))
    assert ids.shape == (7, 200, 200)
    # corners x 8..12, y -1..1 m -> cells round((p + 50) / 0.5): rows 116..124, columns 98..102, edges included
    expected = np.zeros((200, 200), np.int32)
    expected[116:125, 98:103] = 1
    assert all(np.array_equal(frame, expected) for frame in ids)


def test_the_frame_is_the_present_ego_pose_with_yaw_only():
    """LiDAR 1 m ahead of the ego origin, yawed 90 deg; the car pitched 10 deg: PowerBEV's frame
    keeps the ego's yaw (90 + 30 deg in the world) and drops its pitch."""
    ego_from_lidar = geometry.make_transform(geometry.yaw_to_matrix(np.pi / 2), (1.0, 0.0, 0.0))
    pitch = geometry.make_transform(np.array([[np.cos(0.17), 0, np.sin(0.17)], [0, 1, 0],
                                              [-np.sin(0.17), 0, np.cos(0.17)]]), (0.0, 0.0, 0.0))
    global_from_ego = geometry.make_transform(geometry.yaw_to_matrix(np.pi / 6), (100.0, 50.0, 3.0)) @ pitch
    meta = _meta([_instance(1, {t: (0.0, -9.0) for t in range(-2, 5)})], global_from_ego @ ego_from_lidar,
                 ego_from_lidar)
    flat = bev.flat_ego_from_lidar(meta, np.eye(4))
    # LiDAR (0, -9) is ego (1 + 9, 0) before the pitch; the flat frame undoes the pitch about the ego origin
    np.testing.assert_allclose(flat, pitch @ ego_from_lidar, atol=1e-12)
    ids = bev.bev_labels(meta, *LONG, "nuscenes", np.eye(4))
    rows, cols = np.nonzero(ids[2])
    # the box's length along the LiDAR's x is the ego's y: cells 96..104; its bottom (z -0.75 m) at ego x 9..11
    # pitched: x' = cos(0.17) x + sin(0.17) z = 8.74..10.72 m -> rows 117..121
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (117, 121, 96, 104)
    # without the stored calibration: the fallback's
    old = _meta(meta.instances, global_from_ego @ ego_from_lidar)
    assert np.array_equal(bev.bev_labels(old, *LONG, "nuscenes", ego_from_lidar), ids)


def test_powerbevs_rules_range_categories_first_drawn_and_held_poses():
    instances = [
        _instance(1, {t: (48.5, 0.0) for t in range(-2, 5)}),  # a corner beyond 50 m: never drawn
        _instance(2, {t: (0.0, 10.0) for t in range(-2, 5)}, "human.pedestrian.adult"),  # not a vehicle
        _instance(3, {-2: (60.0, -10.0), -1: (60.0, -10.0), 0: (60.0, -10.0), 1: (20.0, -10.0), 2: (20.0, -10.0)}),
        _instance(4, {-2: (-20.0, 0.0), -1: (-19.5, 0.0), 0: (-19.0, 0.0), 1: (-18.5, 0.0), 2: (-17.5, 0.6)}),
    ]
    ids = bev.bev_labels(_meta(instances), *LONG, "nuscenes", np.eye(4))
    present = set(np.unique(ids)) - {0}
    assert present == {4}  # 1 outside, 2 a pedestrian, 3 first inside at t = 1
    assert 2 in set(np.unique(bev.bev_labels(_meta(instances), *LONG, "nuscenes", np.eye(4), categories="gmo")))
    assert not (ids[5:] == 4).any()  # its track ends at t = 2
    held = bev.bev_labels(_meta(instances), *LONG, "nuscenes", np.eye(4), poses="powerbev")
    # held: -20 (t -2 .. 0: each within 1 m of the held pose), -18.5 at t = 1 (1.5 m), kept at t = 2 (1 m, 0.6 m),
    # and to the end of the sequence
    rows = [np.nonzero((frame == 4).any(1))[0] for frame in held]
    assert [int(r.min()) for r in rows] == [56, 56, 56, 59, 59, 59, 59]
    # Lyft: PowerBEV's five vehicle categories
    lyft = [_instance(1, {t: (5.0, 0.0) for t in range(-2, 5)}, "other_vehicle"),
            _instance(2, {t: (-5.0, 0.0) for t in range(-2, 5)}, "car")]
    assert set(np.unique(bev.bev_labels(_meta(lyft), *LONG, "lyft", np.eye(4)))) == {0, 2}


def test_interpolated_boxes_are_held_with_powerbevs_poses():
    instance = _instance(1, {-2: (0.0, 0.0), -1: (3.0, 0.0), 0: (6.0, 0.0), 1: (9.0, 0.0), 2: (12.0, 0.0)})
    next(box for box in instance.boxes if box["t"] == 1)["interpolated"] = True  # a gap the builder filled
    built = bev.bev_labels(_meta([instance]), *LONG, "nuscenes", np.eye(4))
    held = bev.bev_labels(_meta([instance]), *LONG, "nuscenes", np.eye(4), poses="powerbev")
    assert np.array_equal(built[:3], held[:3]) and not np.array_equal(built[3], held[3])
    assert np.array_equal(held[3], held[2])  # the gap at t = 1 holds t = 0's box


def test_bev_iou_and_vpq_by_hand():
    gt = np.zeros((5, 10, 10), np.int64)
    gt[:, 1:4, 1:4] = 1  # 9 cells
    gt[:, 6:8, 6:8] = 2  # 4 cells
    pred = gt.copy()
    pred[3][pred[3] == 1] = 7  # the first instance changes its id at t = 3
    pred[:, 6, 6:8] = 0  # the second: 2 of 4 cells, IoU 0.5: no match
    iou, panoptic = BEVIoU(5), BEVPanoptic(5)
    iou.update(pred > 0, gt > 0)
    panoptic.update(pred, gt)
    result = iou.compute()
    assert result["IoU"]["GMO"] == pytest.approx(100 * 11 / 13)
    vpq = panoptic.compute()
    # instance 1: TP at t = 0, 1, 2; at 3 a new id (FN + FP); at 4 the old id again (FN + FP); instance 2: FN + FP
    assert vpq["counts"] == {"TP": 3, "FP": 2 + 5, "FN": 2 + 5}
    assert vpq["VPQ"] == pytest.approx(100 * 3 / (3 + 3.5 + 3.5)) and vpq["SQ"] == pytest.approx(100.0)
    assert vpq["VPQ_per_frame"][:3] == pytest.approx([100 / 2] * 3)
    merged = BEVPanoptic(5)
    merged.merge_state(panoptic)
    assert merged.compute()["VPQ"] == pytest.approx(vpq["VPQ"])
    with pytest.raises(ValueError, match="expected"):
        panoptic.update(pred[:4], gt[:4])


def test_predict_writes_bev_and_eval_scores_it(small_built_world, tmp_path, capsys):
    from test_powerbev_net import tiny

    from cam4docc.cli import main
    from cam4docc.engine.predict import predict
    from cam4docc.engine.train import train

    config = tiny("trainer.max_steps=1", "data.workers=0", "trainer.accelerator=cpu", "trainer.progress_bar=false",
                  "trainer.limit_val_batches=0", small_grid=True)
    trained = train(config, small_built_world, tmp_path / "run")
    pred = tmp_path / "pred"
    predict(trained["checkpoint"], str(small_built_world), str(pred), workers=0)
    val = io.list_sequences(small_built_world, "val")
    forecast = bev.read_bev_forecast(pred, val[0])
    assert forecast["segmentation"].shape == (5, 64, 64) and forecast["instance"].dtype == np.int32
    assert forecast["x_bound"].tolist() == list(config.model.powerbev.x_bound)
    # the ground truth itself as a forecast scores 100
    perfect = tmp_path / "perfect"
    index = io.read_index(small_built_world)
    for sequence_id in val:
        gt = bev.bev_labels(io.read_meta(small_built_world, sequence_id), forecast["x_bound"], forecast["y_bound"],
                            index.source, np.eye(4))[index.num_past:]
        bev.write_bev_forecast(perfect, sequence_id, gt > 0, gt, forecast["x_bound"], forecast["y_bound"])
    out = tmp_path / "bev.json"
    assert main(["eval", "--protocol", "bev", "--data", str(small_built_world), "--pred", f"PowerBEV={pred}",
                 "--pred", f"truth={perfect}", "--json", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "PowerBEV's BEV task" in printed and "VPQ" in printed
    result = json.loads(out.read_text())["methods"]
    assert result["truth"]["IoU"]["GMO"] == pytest.approx(100.0) and result["truth"]["VPQ"] == pytest.approx(100.0)
    assert result["truth"]["counts"]["TP"] > 0 and 0.0 <= result["PowerBEV"]["VPQ"] <= 100.0
    assert main(["eval", "--protocol", "bev", "--data", str(small_built_world), "--pred", str(perfect),
                 "--bev-crop", "15", "--json", str(out), "--no-progress"]) == 0
    cropped = json.loads(out.read_text())["methods"]["forecast"]
    assert cropped["crop"] == 15.0 and cropped["IoU"]["GMO"] == pytest.approx(100.0)
    assert "within +-15 m" in capsys.readouterr().out
    # a BEV file of another writer is refused
    (pred / "writer.json").write_text(json.dumps({"method": "someone else"}))
    assert main(["eval", "--protocol", "bev", "--data", str(small_built_world), "--pred", str(pred),
                 "--no-progress"]) == 2
    assert "another run" in capsys.readouterr().err


def test_fierys_short_range_crop():
    from cam4docc.engine.eval_bev import crop_cells

    assert crop_cells(LONG, 15.0) == (slice(70, 130), slice(70, 130))  # FIERY's EVALUATION_RANGES['30x30']
    assert crop_cells(LONG, None) == (slice(None), slice(None))
    assert crop_cells(((-51.2, 51.2, 1.6), (-51.2, 51.2, 1.6)), 15.0) == (slice(23, 41), slice(23, 41))
    with pytest.raises(ValueError, match="no cell"):
        crop_cells(LONG, 0.2)
