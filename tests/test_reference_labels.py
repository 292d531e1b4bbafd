"""``build.preset=reference``: the reference implementation's task-1 rules, one by one, and (with
a mirror of the reference) its own label code run on a synthetic world against our build, as V1.1
(one GMO class) and V1.2 (``build.gmo_classes=eight``: ``tests/reference/label_harness.py``).

The comparison runs when ``CAM4DOCC_REF_MIRROR`` names a bare git mirror of github
haomo-ai/Cam4DOcc and ``CAM4DOCC_REF_HARNESS`` the reference harness (the folder with
``ref_labels.py`` and ``compare.py``); ``CAM4DOCC_REF_WORK`` (optional) keeps the world and the
reference's labels between runs: the reference takes 1-4 minutes per sequence on 2 cores.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from reference import label_harness

from cam4docc import io
from cam4docc.builder.config import BuildConfig
from cam4docc.builder.reference_mode import (
    block_centres,
    block_instances,
    box_index_range,
    fill_boxes,
    reference_labels,
    refine_poses,
)
from cam4docc.builder.runner import run_build
from cam4docc.builder.sequences import Window
from cam4docc.builder.tracks import scene_tracks
from cam4docc.config import GridConfig
from cam4docc.geometry import VoxelGrid, box_corners
from cam4docc.sources.nuscenes import NuScenesSource
from cam4docc.sources.records import BoxRecord, KeyFrameRecord, SceneRecord
from cam4docc.synthetic import generate
from cam4docc.tasks import GMO_CATEGORIES

GRID = VoxelGrid((-8.0, -8.0, -2.0), (8.0, 8.0, 2.0), 0.2)  # 80 x 80 x 20
CAR = (1.8, 4.2, 1.4)
UPRIGHT = np.array([1.0, 0.0, 0.0, 0.0])


def scene_of(annotations):
    """A 7-frame scene, identity poses: ``annotations[k]`` = [(token, x, y, visibility)], in order."""
    frames = tuple(
        KeyFrameRecord(f"s{k}", k, 500_000 * k, f"l{k}", "p", np.eye(4), np.eye(4), (), tuple(
            BoxRecord(f"a{k}{token}", token, "vehicle.car", vis, np.array([x, y, 0.0]), np.array(CAR), UPRIGHT, 5)
            for token, x, y, vis in annotations[k]))
        for k in range(7)
    )
    return SceneRecord("tok", "scene-0001", "val", frames)


def test_box_fill_rounds_corner_indices_and_fills_inclusive():
    grid = VoxelGrid((0.0, 0.0, 0.0), (4.0, 4.0, 4.0), 0.2)
    size = [0.62, 0.74, 0.62]  # (w, l, h): x 0.33..1.07, y and z 0.69..1.31
    lo, hi = box_index_range(grid, box_corners([0.7, 1.0, 1.0], size, np.eye(3)))
    assert lo.tolist() == [2, 3, 3] and hi.tolist() == [5, 7, 7]  # round(1.65) = 2 .. round(5.35) = 5, ...
    flat, ids = fill_boxes(grid, [(7, lo, hi)])
    assert len(flat) == 4 * 5 * 5 and set(ids.tolist()) == {7}
    paper = grid.unflatten(grid.voxels_in_box([0.7, 1.0, 1.0], size, np.eye(3)))
    assert sorted(set(paper[:, 0].tolist())) == [2, 3, 4]  # the paper's rule: voxel centres inside the box


def test_box_with_a_corner_outside_the_grid_is_not_drawn_one_on_the_edge_is():
    grid = VoxelGrid((0.0, 0.0, 0.0), (4.0, 4.0, 4.0), 0.2)
    assert box_index_range(grid, box_corners([3.8, 2.0, 2.0], [1.0, 0.41, 1.0], np.eye(3))) is None
    lo, hi = box_index_range(grid, box_corners([3.8, 2.0, 2.0], [1.0, 0.4, 1.0], np.eye(3)))
    assert lo[0] == 18 and hi[0] == 19  # round(4.0 / 0.2) = 20, clipped to the last voxel


def test_a_later_box_overwrites_an_earlier_one():
    first, second = (1, np.array([0, 0, 0]), np.array([3, 0, 0])), (2, np.array([2, 0, 0]), np.array([5, 0, 0]))
    flat, ids = fill_boxes(GRID, [first, second])
    assert GRID.unflatten(flat)[:, 0].tolist() == [0, 1, 2, 3, 4, 5] and ids.tolist() == [1, 1, 2, 2, 2, 2]


def test_refine_holds_gaps_and_moves_up_to_one_metre_to_the_end():
    def pose(x, y=0.0):
        return np.array([x, y, 0.0]), np.eye(3)

    poses = {-2: pose(0.0), -1: pose(0.5), 0: pose(1.2), 2: pose(1.9), 3: pose(1.9, 1.3)}
    refined = refine_poses(poses, last_t=4)
    assert sorted(refined) == [-2, -1, 0, 1, 2, 3, 4]
    xy = [refined[t][0][:2].tolist() for t in sorted(refined)]
    assert xy == [[0.0, 0.0], [0.0, 0.0], [1.2, 0.0], [1.2, 0.0], [1.2, 0.0], [1.9, 1.3], [1.9, 1.3]]


def test_block_mode_matches_torch_mode_as_the_reference_uses_it():
    """Empty voxels of an occupied block become distinct negative values before ``torch.mode``
    (the smallest of the most frequent values): an id seen once in a block loses."""
    grid = VoxelGrid((0.0, 0.0, 0.0), (1.6, 1.6, 1.6), 0.2)  # 8^3 voxels, 2^3 blocks
    rng = np.random.default_rng(0)
    for _ in range(20):
        dense = rng.choice([0, 0, 0, 0, 1, 2, 3], size=grid.shape) * (rng.random(grid.shape) < rng.random())
        flat = np.flatnonzero(dense)
        blocks, owner = block_instances(grid, flat, dense.reshape(-1)[flat])
        cells = torch.from_numpy(dense).reshape(2, 4, 2, 4, 2, 4).permute(0, 2, 4, 1, 3, 5).reshape(8, 64).clone()
        occupied = cells.sum(1) > 0
        values = cells[occupied]
        values[values == 0] = -torch.arange(int((values == 0).sum())) - 1
        cells[occupied] = values
        expected = torch.mode(cells, dim=-1)[0].clamp(min=0).numpy()
        got = np.zeros(8, np.int64)
        got[blocks] = owner
        assert got.tolist() == expected.tolist()


def test_block_centre_is_the_rounded_block_mean_at_a_block_centre():
    grid = VoxelGrid((0.0, 0.0, 0.0), (3.2, 1.6, 1.6), 0.2)  # 16 x 8 x 8 voxels, 4 x 2 x 2 blocks
    index = np.array([[x, y, 0] for x in (0, 1, 4, 5) for y in (0, 1)])  # 4 voxels in block x = 0, 4 in x = 1
    flat = np.sort(grid.flatten(index))
    centres = block_centres(grid, flat, np.full(len(flat), 1), num_ids=2)
    np.testing.assert_allclose(centres[1], [0.4, 0.4, 0.4])  # mean block x 0.5 rounds to 0 (half to even)
    assert np.isnan(centres[2]).all()
    lone = block_centres(grid, flat[:1], np.array([1]), num_ids=1)  # no block of its own: its voxels' mean
    np.testing.assert_allclose(lone[1], grid.flat_to_centre(flat[:1])[0])


def test_window_selection_order_refinement_and_range():
    """Ids by first appearance; visibility 1 skipped until seen; newcomers at t > 0 and instances
    never inside the grid at t <= 0 get no voxels; tracks held to the end."""
    def annotations(k):  # key frame k is t = k - 2
        boxes = [("a", -4.0 + 0.3 * k, 0.0, 4), ("b", 0.0, 4.0, 3 if k == 1 else 1),
                 ("d", 4.0, -4.0, 1 if k <= 2 else 4), ("e", 20.0 - 2.5 * k, 0.0, 4)]  # e enters the grid at t = 4
        return boxes + ([("f", -4.0, -5.0, 4)] if k <= 2 else [("c", 0.0, 0.0, 4)])

    scene = scene_of([annotations(k) for k in range(7)])
    window = Window("scene-0001", 0, 2, 4)
    instances, gmo, centres = reference_labels(scene, scene_tracks(scene), window, np.eye(4), GRID)
    assert [(i.id, i.track.instance_token) for i in instances] == [(1, "a"), (2, "e"), (3, "f"), (4, "b")]
    assert {i.track.instance_token: i.first_t for i in instances} == {"a": -2, "e": -2, "f": -2, "b": -1}
    assert all(i.last_t == 4 for i in instances)
    labelled = {i.track.instance_token: i.labelled for i in instances}
    assert labelled == {"a": (0, 1, 2, 3, 4), "e": (), "f": (0, 1, 2, 3, 4), "b": (0, 1, 2, 3, 4)}
    a_x = [instances[0].boxes[t].centre[0] for t in range(-2, 5)]
    np.testing.assert_allclose(a_x, [-4.0, -4.0, -4.0, -4.0, -2.8, -2.8, -2.8])  # moves once, at t = 2 (1.2 m)

    def voxels(t):
        flat, values = gmo.frame(t)
        return dict(zip(flat.tolist(), values["instance"].tolist()))

    assert voxels(0) == voxels(1) != voxels(2) and set(voxels(4).values()) == {1, 3, 4}
    assert centres.shape == (7, 5, 3) and np.isnan(centres[:, 2]).all() and np.isfinite(centres[:, 1]).all()


def test_reference_preset_refuses_the_paper_options_and_grids_off_its_blocks():
    assert BuildConfig(preset="reference").label_options()["preset"] == "reference"
    with pytest.raises(ValueError, match="drop build.box_mode"):
        BuildConfig(preset="reference", box_mode="hull")
    with pytest.raises(ValueError, match="multiple of 4"):
        BuildConfig(preset="reference", grid=GridConfig((-8.0, -8.0, -1.0), (8.0, 8.0, 1.0), 0.2))


def test_reference_preset_builds_every_task_on_the_synthetic_world(mini_world, tmp_path):
    source = NuScenesSource(mini_world.dataroot, mini_world.version, mini_world.occupancy_root)
    summary = run_build(source, tmp_path, BuildConfig(preset="reference"), progress=False)
    assert summary["sequences_written"] == 4 and summary["instances"] > 0
    assert io.read_index(tmp_path).options["preset"] == "reference"
    for sequence_id in io.list_sequences(tmp_path):
        labels, meta = io.SequenceLabels(tmp_path, sequence_id), io.read_meta(tmp_path, sequence_id)
        ids = {i.id for i in meta.instances}
        assert ids == set(range(1, len(ids) + 1)) and all(i.last_t == 4 for i in meta.instances)
        assert set(labels.gmo.values["instance"].tolist()) <= ids
        assert set(labels.fine.values["instance"].tolist()) - {0} <= ids
        assert all(np.isfinite(flow).all() for _, flow in labels.flow(1))


# --------------------------------------------------------------------------- against the reference's own code
SEQUENCES = ["scene-0001_0002", "scene-0002_0004", "scene-0003_0005", "scene-0004_0002", "scene-0004_0003",
             "scene-0004_0005"]


def _harness():
    mirror, harness = os.environ.get("CAM4DOCC_REF_MIRROR"), os.environ.get("CAM4DOCC_REF_HARNESS")
    if not mirror or not harness:
        pytest.skip("set CAM4DOCC_REF_MIRROR (bare git mirror of haomo-ai/Cam4DOcc) and CAM4DOCC_REF_HARNESS "
                    "(the reference harness folder) to compare with the reference's own label code")
    if not (Path(harness) / "ref_labels.py").is_file():
        pytest.fail(f"CAM4DOCC_REF_HARNESS={harness}: no ref_labels.py there")
    return mirror, Path(harness)


def flow_target_agreement(grid, ref_arrays, labels):
    """Per output frame: (voxels whose 0.8 m block belongs to their own instance, how many of them
    have the reference's flow target exactly, voxels with reference flow)."""
    coarse = grid.coarsen(4)
    rows = []
    for t, (flat, flow) in enumerate(labels.flow(1)):
        ids = labels.gmo.frame(t)[1]["instance"].astype(np.int64)
        blocks, owner = block_instances(grid, flat, ids)
        block = coarse.flatten(grid.unflatten(flat) // 4)
        own = owner[np.searchsorted(blocks, block)] == ids
        ref_flat, ref_flow = ref_arrays[f"flowflat{2 + t}"], ref_arrays[f"flow{2 + t}"]
        position = np.minimum(np.searchsorted(ref_flat, block), max(len(ref_flat) - 1, 0))
        has = ref_flat[position] == block if len(ref_flat) else np.zeros(len(block), bool)
        theirs = coarse.flat_to_centre(block) + ref_flow[position] * coarse.voxel_size if len(ref_flat) else 0
        same = has & (np.abs(grid.flat_to_centre(flat) + flow - theirs).max(axis=1) < 1e-4)
        rows.append((int(own.sum()), int((own & same).sum()), int(has.sum()), int(same.sum())))
    return rows


def test_reference_preset_reproduces_the_reference_on_six_sequences(tmp_path):
    mirror, harness = _harness()
    work = Path(os.environ.get("CAM4DOCC_REF_WORK") or tmp_path)
    world, ref_out, built = work / "world", work / "refout", tmp_path / "built"
    if not (world / "v1.0-mini").is_dir():  # the demo's world: 4 scenes x 10 key frames, seed 0
        generate(world, "mini", seed=0, num_scenes=4, frames_per_scene=10, image_size=(90, 160), progress=False)
    run_build(NuScenesSource(world, "v1.0-mini"), built, BuildConfig(preset="reference"), progress=False)
    subprocess.run([sys.executable, str(harness / "ref_labels.py"), "--ref-mirror", mirror, "--dataroot", str(world),
                    "--version", "v1.0-mini", "--out", str(ref_out), "--resume", *SEQUENCES], check=True)
    result = subprocess.run([sys.executable, str(harness / "compare.py"), "--ref-out", str(ref_out), "--built",
                             str(built), "--json", str(tmp_path / "compare.json"), *SEQUENCES],
                            check=True, capture_output=True, text=True)
    print(result.stdout)
    rows = json.loads((tmp_path / "compare.json").read_text())["rows"]
    assert len(rows) == 6 * 5
    assert min(r["iou"] for r in rows) >= 0.99 and min(r["same_token"] for r in rows) >= 0.99
    for sequence_id in SEQUENCES:  # the reference's own ids, not only the same grouping
        reference_ids = json.loads((ref_out / f"{sequence_id}.json").read_text())["instance_map"]
        assert {i.instance_token: i.id for i in io.read_meta(built, sequence_id).instances} == reference_ids

    grid, totals = io.read_index(built).grid, np.zeros(4, np.int64)
    for sequence_id in SEQUENCES:
        for t, row in enumerate(flow_target_agreement(grid, np.load(ref_out / f"{sequence_id}.npz"),
                                                      io.SequenceLabels(built, sequence_id))):
            assert row[0] == row[1], f"{sequence_id} t={t}: a voxel of its own block off the reference's flow target"
            totals += row
    print(f"flow target: {totals[1]} of {totals[0]} voxels in a block of their own instance exact; "
          f"{totals[3]} of {totals[2]} voxels with reference flow ({totals[3] / totals[2]:.4f})")


# --------------------------------------------------------------------------- V1.2 against the reference's own code
#: Demo-world sequences that hold all eight categories between them (scene-0002_0005: a construction
#: worker, which V1.2 labels a construction vehicle, and a truck; scene-0003_0002: a trailer).
SEQUENCES_V12 = ["scene-0002_0005", "scene-0003_0002", "scene-0004_0002"]


def compare_v12(ref_arrays, ref_map, labels, meta):
    """Per output frame t = 0..Nf of one sequence: (voxels, voxels of each category 1..8) of the
    reference's frame 2 + t, after asserting that our voxels, categories and instance ids are its own."""
    assert {i.instance_token: i.id for i in meta.instances} == ref_map
    eight = labels.sparse_labels(1, "eight")
    rows = []
    for t in range(eight.num_frames):
        flat, values = eight.frame(t)
        ref_flat, ref_label, ref_instance = (ref_arrays[f"{name}{2 + t}"] for name in ("seg", "segval", "inst"))
        np.testing.assert_array_equal(flat, ref_flat, err_msg=f"{meta.sequence_id} t={t}: GMO voxels")
        np.testing.assert_array_equal(values["label"], ref_label, err_msg=f"{meta.sequence_id} t={t}: categories")
        np.testing.assert_array_equal(labels.gmo.frame(t)[1]["instance"], ref_instance,
                                      err_msg=f"{meta.sequence_id} t={t}: instance ids")
        rows.append((len(flat), np.bincount(values["label"], minlength=9)[1:]))
    return rows


def test_reference_preset_eight_classes_reproduces_the_reference_v12(tmp_path):
    """``build.preset=reference build.gmo_classes=eight`` against the reference's label code with its
    V1.2 settings (``class_names``, ``use_separate_classes=True``), on the demo world: every voxel, its
    semantic id and its instance id identical; the union of the categories is our V1.1 build's GMO."""
    located = label_harness.locate()
    if isinstance(located, str):
        pytest.skip(located)
    mirror, harness = located
    work = Path(os.environ.get("CAM4DOCC_REF_WORK") or tmp_path)
    world, ref_out = work / "world", work / "refout-v12"
    if not (world / "v1.0-mini").is_dir():  # the demo's world: 4 scenes x 10 key frames, seed 0
        generate(world, "mini", seed=0, num_scenes=4, frames_per_scene=10, image_size=(90, 160), progress=False)
    seconds = label_harness.run_v12(mirror, harness, world, "v1.0-mini", SEQUENCES_V12, ref_out)
    source = NuScenesSource(world, "v1.0-mini")
    for mode in ("one", "eight"):
        run_build(source, tmp_path / mode, BuildConfig(preset="reference", gmo_classes=mode), progress=False)
    totals = np.zeros(8, np.int64)
    for sequence_id in SEQUENCES_V12:
        ref_map = json.loads((ref_out / f"{sequence_id}.json").read_text())["instance_map"]
        labels = io.SequenceLabels(tmp_path / "eight", sequence_id)
        rows = compare_v12(np.load(ref_out / f"{sequence_id}.npz"), ref_map, labels,
                           io.read_meta(tmp_path / "eight", sequence_id))
        one = io.SequenceLabels(tmp_path / "one", sequence_id).gmo
        np.testing.assert_array_equal(labels.gmo.index, one.index)  # (no emergency vehicle in the world)
        np.testing.assert_array_equal(labels.gmo.offsets, one.offsets)
        for t, (voxels, per_category) in enumerate(rows):
            print(f"{sequence_id} t={t}: {voxels} voxels identical, per category {per_category.tolist()}")
            totals += per_category
    print(f"V1.2: {len(SEQUENCES_V12)} sequences x 5 frames identical; voxels per category "
          f"{dict(zip(GMO_CATEGORIES, totals.tolist()))}; reference seconds {seconds}")
    assert (totals > 0).all(), "the compared sequences should hold every category"
