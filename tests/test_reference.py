import json

import numpy as np
import pytest

from cam4docc import io
from cam4docc.builder.voxelise import voxelise_boxes
from cam4docc.engine.evaluate import evaluate
from cam4docc.engine.reference import ReferenceError, predict_reference, reference_forecast
from cam4docc.geometry import VoxelGrid, yaw_to_matrix, yaw_to_quaternion

GRID = VoxelGrid((-8.0, -8.0, -1.0), (8.0, 8.0, 1.0), 0.2)  # 80 x 80 x 10
NP, NF = 2, 4
CAR, PEDESTRIAN, GROUND = (1.8, 4.2, 1.4), (0.6, 0.6, 1.4), 11
OFFSET = np.array([0.013, 0.027, 0.031])


def write_root(root, agents, with_boxes=True, sequence_id="scene-0001_0002"):
    """A built root of one sequence whose agents move at constant velocity.

    agents: list of (centre at t = 0, velocity per key frame (3,) m, yaw, size). Labels are
    made with the builder's own box voxelisation; fine labels = the box voxels (class car)
    plus a static ground layer (driveable surface) at the lowest z."""
    io.write_index(root, io.DatasetIndex(grid=GRID, num_past=NP, num_future=NF, source="test", version="v",
                                         dataroot=".", has_fine=True, frame_interval=0.5,
                                         options={"box_mode": "oriented"}))
    centres = np.full((NP + NF + 1, len(agents) + 1, 3), np.nan, np.float32)
    boxes = {t: [] for t in range(-NP, NF + 1)}
    for k, (centre, velocity, yaw, size) in enumerate(agents, start=1):
        for t in range(-NP, NF + 1):
            # The offset keeps box faces off voxel centres, where float rounding decides.
            c = np.asarray(centre, np.float64) + OFFSET + t * np.asarray(velocity, np.float64)
            centres[NP + t, k] = c
            boxes[t].append((k, c, np.asarray(size), yaw_to_matrix(yaw)))
    ground = GRID.flatten(np.stack(np.meshgrid(np.arange(80), np.arange(80), [0], indexing="ij"), -1).reshape(-1, 3))
    gmo_frames, fine_frames = [], []
    for t in range(NF + 1):
        flat, ids = voxelise_boxes(GRID, boxes[t])
        gmo_frames.append((flat, {"instance": ids}))
        fine_flat = np.concatenate([flat, np.setdiff1d(ground, flat)])
        cls = np.concatenate([np.full(len(flat), 4, np.uint8), np.full(len(fine_flat) - len(flat), GROUND, np.uint8)])
        instance = np.concatenate([ids, np.zeros(len(fine_flat) - len(flat), np.uint16)])
        fine_frames.append((fine_flat, {"cls": cls, "instance": instance}))
    frames = [io.FrameMeta(t=t, sample_token=f"s{t}", timestamp=500_000 * t, lidar_token=f"l{t}", lidar_path="p",
                           global_from_lidar=np.eye(4).tolist(), present_from_lidar=np.eye(4).tolist(), cameras=[])
              for t in range(-NP, NF + 1)]
    instances = [
        io.InstanceMeta(
            id=k, instance_token=f"i{k}", category="vehicle.car", gmo_class="car", first_t=-NP, last_t=NF,
            boxes=[{"t": t, "centre": boxes[t][k - 1][1].tolist(), "size": list(size),
                    "rotation": yaw_to_quaternion(yaw).tolist()} for t in range(-NP, NF + 1)] if with_boxes else [],
        )
        for k, (_, _, yaw, size) in enumerate(agents, start=1)
    ]
    meta = io.SequenceMeta(sequence_id=sequence_id, split="val", scene_token="tok", scene_name="scene-0001",
                           frames=frames, instances=instances)
    io.write_sequence(root, meta, io.SparseFrames.from_frames(GRID.shape, gmo_frames), centres,
                      io.SparseFrames.from_frames(GRID.shape, fine_frames))


# Non-integer voxel motion (0.37 m per frame) and a diagonal heading: the boxes are re-voxelised.
AGENTS = [
    ((-5.0, -3.0, 0.0), (0.9, 0.0, 0.0), 0.0, CAR),
    ((4.0, 4.0, 0.0), (-0.37, -0.53, 0.0), 2.1, CAR),
    ((-3.0, 5.0, 0.0), (0.2, -0.1, 0.0), 0.4, PEDESTRIAN),
    ((5.0, -5.0, 0.0), (0.0, 0.0, 0.0), 1.0, CAR),  # parked
]


def test_constant_velocity_oracle_is_perfect_on_constant_velocity_scene(tmp_path):
    write_root(tmp_path / "gt", AGENTS)
    written = predict_reference(tmp_path / "gt", tmp_path / "pred", "constant-velocity", 1, progress=False)
    assert written == ["scene-0001_0002"]
    result = evaluate(tmp_path / "gt", tmp_path / "pred", 1, vpq=True, progress=False)
    assert result["IoU_c"]["GMO"] == pytest.approx(100.0)
    assert result["IoU_f"]["GMO"] == pytest.approx(100.0)
    assert result["VPQ"] == pytest.approx(100.0)
    summary = json.loads((tmp_path / "pred" / "reference.json").read_text())
    assert summary["reference"] == "constant-velocity" and summary["sequences"] == 1
    # The forecast's flow is the ground truth's 3D backward centripetal flow.
    labels = io.SequenceLabels(tmp_path / "gt", "scene-0001_0002")
    flow = io.read_prediction(tmp_path / "pred", "scene-0001_0002")["flow"]
    for (gt_index, gt_flow), (index, pred_flow) in zip(labels.flow(1), flow):
        np.testing.assert_array_equal(index, gt_index)
        np.testing.assert_allclose(pred_flow, gt_flow, atol=1e-4)


def test_static_oracle_is_exact_at_present_and_worse_when_agents_move(tmp_path):
    write_root(tmp_path / "gt", AGENTS)
    predict_reference(tmp_path / "gt", tmp_path / "pred", "static-oracle", 1, progress=False)
    result = evaluate(tmp_path / "gt", tmp_path / "pred", 1, progress=False)
    assert result["IoU_c"]["GMO"] == pytest.approx(100.0)
    assert result["IoU_f"]["GMO"] < 90.0
    per_step = result["IoU_per_step"]["GMO"]
    assert all(a >= b for a, b in zip(per_step, per_step[1:]))  # drifts apart with time
    stored = io.read_prediction(tmp_path / "pred", "scene-0001_0002")["occupancy"]
    assert all(np.array_equal(stored[0], stored[t]) for t in range(1, NF + 1))


@pytest.mark.parametrize("task", [2, 3, 4])
def test_constant_velocity_on_fine_tasks_with_whole_voxel_motion(tmp_path, task):
    agents = [((-5.0, -3.0, 0.0), (0.8, 0.0, 0.0), 0.0, CAR), ((3.0, 4.0, 0.0), (0.0, -0.6, 0.0), np.pi / 2, CAR)]
    write_root(tmp_path / "gt", agents)
    predict_reference(tmp_path / "gt", tmp_path / "pred", "constant-velocity", task, with_flow=False, progress=False)
    result = evaluate(tmp_path / "gt", tmp_path / "pred", task, vpq=True, progress=False)
    assert result["IoU_f"]["GMO"] == pytest.approx(100.0)
    if task in (3, 4):
        assert result["IoU_f"]["GSO"] == pytest.approx(100.0)
    assert result["VPQ"] == pytest.approx(100.0)
    assert "flow" not in io.read_prediction(tmp_path / "pred", "scene-0001_0002")


def test_without_stored_boxes_the_voxels_are_shifted(tmp_path):
    agents = [((-5.0, -3.0, 0.0), (0.8, 0.2, 0.0), 0.3, CAR)]  # whole-voxel motion: shifting is exact
    write_root(tmp_path / "gt", agents, with_boxes=False)
    predict_reference(tmp_path / "gt", tmp_path / "pred", "constant-velocity", 1, progress=False)
    assert evaluate(tmp_path / "gt", tmp_path / "pred", 1, progress=False)["IoU_f"]["GMO"] == pytest.approx(100.0)


def test_agent_leaving_range_and_empty_scene(tmp_path):
    # A car that drives out of the grid: its forecast voxels are clipped, not an error.
    write_root(tmp_path / "gt", [((6.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0.0, CAR)])
    labels = io.SequenceLabels(tmp_path / "gt", "scene-0001_0002")
    forecast = reference_forecast(labels, io.read_meta(tmp_path / "gt", "scene-0001_0002"), "constant-velocity", 1)
    counts = np.diff(forecast.offsets)
    assert counts[0] > counts[-1] and np.all(forecast.index < GRID.num_voxels)
    write_root(tmp_path / "empty", [])
    predict_reference(tmp_path / "empty", tmp_path / "pred", "constant-velocity", 4, progress=False)
    stored = io.read_prediction(tmp_path / "pred", "scene-0001_0002")
    assert np.all(stored["occupancy"][:, :, :, 0] == 2) and not np.any(stored["occupancy"] == 1)


def test_bad_requests_are_named(tmp_path):
    write_root(tmp_path / "gt", AGENTS[:1])
    with pytest.raises(ReferenceError, match="unknown reference"):
        predict_reference(tmp_path / "gt", tmp_path / "pred", "oracle", 1)
    with pytest.raises(ReferenceError, match="task"):
        predict_reference(tmp_path / "gt", tmp_path / "pred", "static-oracle", 7)
    with pytest.raises(ReferenceError, match="no sequences"):
        predict_reference(tmp_path / "gt", tmp_path / "pred", "static-oracle", 1, split="train")


def test_cli_predict_reference_then_eval(tmp_path, capsys):
    from cam4docc.cli import main

    write_root(tmp_path / "gt", AGENTS)
    argv = [
        "predict",
        "--reference",
        "constant-velocity",
        "--data",
        str(tmp_path / "gt"),
        "--out",
        str(tmp_path / "pred"),
        "--split",
        "val",
        "--task",
        "1",
    ]
    assert main(argv) == 0
    assert "1 constant-velocity predictions" in capsys.readouterr().out
    assert main([*argv[:-4], "--split", "all", "--task", "1", "--overwrite"]) == 0  # (every split, as eval's)
    assert "1 constant-velocity predictions" in capsys.readouterr().out
    assert main(["eval", "--data", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"), "--task", "1", "--vpq",
                 "--json", str(tmp_path / "result.json"), "--no-progress"]) == 0
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["IoU_f"]["GMO"] == pytest.approx(100.0) and result["VPQ"] == pytest.approx(100.0)
    # Errors are one line, not a traceback.
    assert main(["predict", "--data", str(tmp_path / "gt"), "--out", str(tmp_path / "p2")]) == 2
    assert "--ckpt" in capsys.readouterr().err
    assert main(argv[:-1] + ["2", "--split", "train"]) == 2
    assert "no sequences" in capsys.readouterr().err


def test_end_to_end_synthetic_constant_velocity_world(constant_velocity_world, tmp_path):
    """Synthetic nuScenes world -> cam4docc build -> reference forecasts -> evaluation."""
    from cam4docc.builder.config import BuildConfig
    from cam4docc.builder.runner import run_build
    from cam4docc.sources.nuscenes import NuScenesSource

    info = constant_velocity_world
    run_build(NuScenesSource(info.dataroot, info.version), tmp_path / "built", BuildConfig(), progress=False)
    sequences = io.list_sequences(tmp_path / "built", "val")
    assert sequences and any(io.read_meta(tmp_path / "built", s).instances for s in sequences)
    predict_reference(tmp_path / "built", tmp_path / "cv", "constant-velocity", 1, split="val", progress=False)
    result = evaluate(tmp_path / "built", tmp_path / "cv", 1, vpq=True, split="val", progress=False)
    assert result["IoU_f"]["GMO"] == pytest.approx(100.0)
    assert result["VPQ"] == pytest.approx(100.0)
    predict_reference(tmp_path / "built", tmp_path / "static", "static-oracle", 1, split="val", progress=False)
    static = evaluate(tmp_path / "built", tmp_path / "static", 1, split="val", progress=False)
    assert static["IoU_c"]["GMO"] == pytest.approx(100.0) and static["IoU_f"]["GMO"] < 90.0


def coarse_config(factor: int, rule: str = "occupied"):
    from cam4docc.engine.config import load_experiment

    return load_experiment("tiny", [f"model.voxel_factor={factor}", f"data.block_rule={rule}"])


def test_coarse_oracle_at_the_label_grid_is_the_ground_truth(tmp_path):
    write_root(tmp_path / "gt", AGENTS)
    predict_reference(tmp_path / "gt", tmp_path / "pred", "coarse-oracle", 3, progress=False, config=coarse_config(1))
    result = evaluate(tmp_path / "gt", tmp_path / "pred", 3, vpq=True, progress=False)
    for name in ("GMO", "GSO"):
        assert result["IoU_c"][name] == pytest.approx(100.0) and result["IoU_f"][name] == pytest.approx(100.0)
    assert result["motion_gain"]["GMO"] > 1.0  # the ground truth moves
    assert json.loads((tmp_path / "pred" / "reference.json").read_text())["voxel_factor"] == 1


@pytest.mark.parametrize("rule", ["occupied", "majority"])
def test_coarse_oracle_is_the_block_targets_upsampled(tmp_path, rule):
    from cam4docc.data.targets import downsample_labels
    from cam4docc.engine.reference import coarse_targets

    write_root(tmp_path / "gt", AGENTS)
    labels = io.SequenceLabels(tmp_path / "gt", "scene-0001_0002")
    config = coarse_config(2, rule)
    scores, flow = coarse_targets(labels, 1, config)
    blocks = downsample_labels(labels.sparse_labels(1), GRID, 2, rule)
    assert scores.shape == (NF + 1, 2, 40, 40, 5) and flow.shape == (NF + 1, 3, 40, 40, 5)
    np.testing.assert_array_equal(scores.argmax(1), np.where(blocks == io.GMO, 1, 0))  # IGNORE blocks: free
    np.testing.assert_array_equal(scores.sum(1), 1.0)
    assert np.abs(flow[1][:, blocks[1] == io.GMO]).max() > 0  # the moving agents' flow, model-voxel units
    predict_reference(tmp_path / "gt", tmp_path / "pred", "coarse-oracle", 1, progress=False, config=config)
    result = evaluate(tmp_path / "gt", tmp_path / "pred", 1, vpq=True, progress=False)
    assert 20.0 < result["IoU_c"]["GMO"] < 100.0 and 20.0 < result["IoU_f"]["GMO"] < 100.0
    stored = io.read_prediction(tmp_path / "pred", "scene-0001_0002")
    gmo = np.pad(blocks[0] == io.GMO, 1)
    interior = [b for b in np.argwhere(gmo[1:-1, 1:-1, 1:-1]) if gmo[tuple(slice(i, i + 3) for i in b)].all()]
    assert interior  # blocks whose 26 neighbours are GMO too: all their voxels upsample to GMO
    for block in interior:
        assert np.all(stored["occupancy"][0][tuple(slice(2 * i, 2 * i + 2) for i in block)] == io.GMO)
    assert stored["instances"][stored["occupancy"] == io.GMO].min() > 0  # instances tracked from the flow


def test_coarse_oracle_needs_the_grid_preset(tmp_path, capsys):
    from cam4docc.cli import main

    write_root(tmp_path / "gt", AGENTS[:1])
    with pytest.raises(ReferenceError, match="--config"):
        predict_reference(tmp_path / "gt", tmp_path / "pred", "coarse-oracle", 1)
    argv = ["predict", "--reference", "coarse-oracle", "--data", str(tmp_path / "gt"), "--out", str(tmp_path / "pred")]
    assert main(argv) == 2 and "--config" in capsys.readouterr().err
    assert main(argv + ["--config", "tiny", "model.voxel_factor=2"]) == 0
    assert json.loads((tmp_path / "pred" / "reference.json").read_text())["voxel_factor"] == 2


def test_coarse_oracle_tracks_instances_by_the_given_options_and_the_others_refuse_them(tmp_path, capsys):
    from cam4docc.cli import main

    write_root(tmp_path / "gt", AGENTS[:1])
    base = ["predict", "--reference", "coarse-oracle", "--data", str(tmp_path / "gt"), "--config", "tiny",
            "model.voxel_factor=2", "--task", "1", "--split", "val"]
    for out, options in (("default", []), ("heavy", ["instances.min_mass=1000000"])):
        assert main(base + ["--out", str(tmp_path / out), *options]) == 0
    default, heavy = (io.read_sparse_prediction(tmp_path / out, "scene-0001_0002") for out in ("default", "heavy"))
    assert default.values["instance"].max() > 0 and heavy.values["instance"].max() == 0  # (no centre that heavy)
    argv = ["predict", "--reference", "constant-velocity", "--data", str(tmp_path / "gt"), "--out",
            str(tmp_path / "cv"), "--split", "val", "instances.min_mass=5"]
    assert main(argv) == 2 and "takes the labels' instances" in capsys.readouterr().err
