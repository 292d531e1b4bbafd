"""Fault injection into the dataset a build reads and the paths a built root stores
(docs/failure-modes.md, cases D*): nothing is lost silently, nothing is read outside its root,
and each case is one line naming its file or record."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from fault_helpers import build_args, copy, edit_table, files_under, one_line_error, write_source
from test_sources_nuscenes import VERSION, moving_car_scene, write_tiny_nuscenes

from cam4docc import io
from cam4docc.cli import main
from cam4docc.sources.nuscenes import NUSCENES_TABLES, SourceError

VAL = "scene-0002_0002"  # the val sequence of the built fixture


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return write_source(tmp_path_factory.mktemp("fault_dataset") / "nuscenes")


@pytest.fixture(scope="module")
def built(source):
    out = source.parent / "built"
    assert main(build_args(source, out)) == 0
    return out


# --------------------------------------------------------------------------- D1, D2: nothing lost
def test_two_scenes_of_one_name_are_refused_naming_both(source, tmp_path, capsys):
    """D1: the second scene found the first one's files, was counted "existing" and never built."""
    twins = copy(source, tmp_path / "src")
    edit_table(twins, "scene", lambda rows: [{**r, "name": "scene-0001"} for r in rows])
    edit_table(twins, "splits", lambda splits: {"train": ["scene-0001"]})
    one_line_error(capsys, build_args(twins, tmp_path / "out"),
                   r"scenes tok-scene-0001 and tok-scene-0002 are both named 'scene-0001'")
    assert not (tmp_path / "out").exists()  # refused before anything is written


def _duplicate_first_record(rows):
    """The table with a second record holding the first one's token (its other fields changed
    where it has any, so the devkit's index keeps a different record); an empty table (the tiny
    world has no attributes) gets two records of one token."""
    rows = rows or [{"token": "attribute-0", "name": "vehicle.moving", "description": ""}]
    twin = {**rows[0], **({"description": "twin"} if "description" in rows[0] else {})}
    return rows + [twin]


@pytest.mark.parametrize("table", NUSCENES_TABLES)
def test_duplicate_token_in_any_table_is_refused_naming_both_records(source, tmp_path, capsys, table):
    """D2: the devkit's token index keeps the last of two records with one token, silently."""
    twins = copy(source, tmp_path / "src")
    edit_table(twins, table, _duplicate_first_record)
    rows = json.loads((twins / VERSION / f"{table}.json").read_text())
    token = rows[0]["token"]
    one_line_error(capsys, build_args(twins, tmp_path / "out"),
                   rf"{table}\.json: token '{token}' is held by two records, at positions 0 and {len(rows) - 1}")


def test_duplicate_token_in_a_lyft_table_is_refused(tmp_path):
    """D2 for Lyft: the same check on the tables LyftDataset loaded."""
    from cam4docc.sources import open_source
    from cam4docc.synthetic.lyft import generate_lyft

    info = generate_lyft(tmp_path / "lyft", "mini", seed=0, num_scenes=1, frames_per_scene=2, image_size=(45, 80),
                         progress=False)
    version = next(p.name for p in (tmp_path / "lyft").iterdir() if (p / "scene.json").is_file())
    open_source("lyft", info.dataroot, version)  # whole, it opens
    path = tmp_path / "lyft" / version / "sample_annotation.json"
    rows = json.loads(path.read_text())
    path.write_text(json.dumps(rows + [rows[0]]))
    with pytest.raises(SourceError, match=rf"sample_annotation\.json: token '{rows[0]['token']}' is held by two"):
        open_source("lyft", info.dataroot, version)


def test_duplicate_check_finds_the_pair_in_a_large_table(source):
    """D2 on a table of 10^5 records (docs/failure-modes.md gives the check's cost on the full
    nuScenes, about 6.5 million records): a sound table passes, the first repeat is named."""
    from cam4docc.sources.base import check_unique_tokens

    records = [{"token": f"{i:032x}"} for i in range(10**5)]
    check_unique_tokens({"sample_data": records}, source)
    records.insert(70_000, {"token": f"{12_345:032x}"})
    with pytest.raises(SourceError, match=f"sample_data.json: token '{12_345:032x}'.* positions 12345 and 70000"):
        check_unique_tokens({"ego_pose": [], "sample_data": records}, source)


# --------------------------------------------------------------------------- D3-D5: stored paths
def test_lidar_token_with_dotdot_is_refused_before_any_read(source, tmp_path, capsys):
    """D3: the occupancy file was read from outside --occ-root and the token stored in the JSON."""
    hostile = copy(source, tmp_path / "src")
    token = "../../../outside/T"
    edit_table(hostile, "sample_data", lambda rows: [
        {**r, "token": token} if r["token"] == "scene-0001-s0-LIDAR_TOP" else r for r in rows])
    (tmp_path / "outside").mkdir()
    shutil.copy(next((source / "occ").rglob("scene-0001-s0-LIDAR_TOP.npy")), tmp_path / "outside" / "T.npy")
    before = files_under(tmp_path)
    pattern = r"sample scene-0001-s0: sample_data '\.\./\.\./\.\./outside/T': LIDAR_TOP token.*'\.\.' component"
    one_line_error(capsys, build_args(hostile, tmp_path / "out"), pattern)
    without_occupancy = build_args(hostile, tmp_path / "out-task1")
    where = without_occupancy.index("--occ-root")
    del without_occupancy[where:where + 2]
    one_line_error(capsys, without_occupancy, pattern)  # the token would still be stored in the JSON
    assert not any(path.endswith(".json") and "scene-0001" in path for path in files_under(tmp_path) - before)


def _edit_camera_path(root, sequence_id, path):
    json_path = io.labels.sequence_path(root, sequence_id, ".json")
    meta = json.loads(json_path.read_text())
    present = next(frame for frame in meta["frames"] if frame["t"] == 0)
    present["cameras"][0]["path"] = str(path)
    json_path.write_text(json.dumps(meta))


@pytest.mark.parametrize("kind", ["absolute", "dotdot"])
@pytest.mark.parametrize("command", ["html", "png"])
def test_stored_camera_path_outside_the_dataroot_is_refused_by_viz(built, source, tmp_path, capsys, kind, command):
    """D4: `viz --html` (and the PNG figures) read a camera image from wherever a sequence's JSON
    pointed; predict and train refuse it through the data loader."""
    data = copy(built, tmp_path / "built")
    outside = tmp_path / "outside.jpg"
    shutil.copy(next((source / "samples" / "CAM_FRONT").glob("*.jpg")), outside)
    _edit_camera_path(data, VAL, outside if kind == "absolute" else "../outside.jpg")
    argv = ["viz", "--data", str(data), "--sequence", VAL]
    argv += ["--html", str(tmp_path / "v.html")] if command == "html" else ["--out", str(tmp_path / "figures")]
    problem = "is an absolute path" if kind == "absolute" else "'..' component"
    one_line_error(capsys, argv, rf"sequence {VAL} \(its \.json\), frame t=0: CAM_FRONT file: .*{problem}")
    assert not (tmp_path / "v.html").exists()


def test_stored_camera_path_outside_the_dataroot_is_refused_by_the_loader(built, tmp_path):
    """D4 for `predict` and `train`: the data loader joins stored paths through the same check."""
    from cam4docc.data import DataConfig, InputSpec, OccupancyDataset
    from cam4docc.io.paths import UnsafePathError
    from cam4docc.sources.nuscenes import CAMERA_CHANNELS

    data = copy(built, tmp_path / "built")
    _edit_camera_path(data, VAL, tmp_path / "outside.jpg")
    dataset = OccupancyDataset(data, "val", 1, InputSpec((32, 64), CAMERA_CHANNELS, 2, 4, 4), DataConfig(augment=False))
    with pytest.raises(UnsafePathError, match=f"{VAL}: camera file: .*is an absolute path"):
        dataset[0]


def test_lidar_file_not_a_whole_number_of_points_is_refused(source, built, tmp_path, capsys):
    """D5: a LiDAR file 2 bytes too long was trained on (np.fromfile drops the tail): the build and
    the data loader refuse it naming the file."""
    from cam4docc.data import DataConfig, DataError, InputSpec, OccupancyDataset
    from cam4docc.sources.nuscenes import CAMERA_CHANNELS

    raw = copy(source, tmp_path / "src")
    present = next(f for f in io.read_meta(built, VAL).frames if f.t == 0)
    lidar = raw / present.lidar_path
    lidar.write_bytes(lidar.read_bytes() + b"\0\0")
    one_line_error(capsys, build_args(raw, tmp_path / "out"),
                   r"scene-0002-s2\.pcd\.bin: 202 bytes is not a whole number of 20-byte points")
    spec = InputSpec((32, 64), CAMERA_CHANNELS, 2, 4, 4)
    dataset = OccupancyDataset(built, "val", 1, spec, DataConfig(dataroot=str(raw), augment=False))
    with pytest.raises(DataError, match=r"scene-0002-s2\.pcd\.bin: 202 bytes is not a whole number of 20-byte"):
        dataset[0]
    assert main(build_args(raw, tmp_path / "skip", "--skip-bad")) == 0  # skips the val sequence, lists why
    summary = json.loads((tmp_path / "skip" / "build_summary.json").read_text())
    assert summary["sequences_written"] == 1 and "202 bytes" in summary["skipped"][0]["reason"]


# --------------------------------------------------------------------------- D6, D7: the chain of samples
def _cut_scene(tmp_path, keep: int, nbr_samples: int):
    """A 12-frame scene whose chain of samples ends after ``keep`` samples, with nbr_samples set."""
    root = tmp_path / "src"
    write_tiny_nuscenes(root, {"scene-0001": moving_car_scene(12)}, occ_root=root / "occ",
                        splits={"train": ["scene-0001"]})
    edit_table(root, "sample", lambda rows: [{**r, "next": ""} if r["token"] == f"scene-0001-s{keep - 1}" else r
                                             for r in rows])
    edit_table(root, "scene", lambda rows: [{**r, "nbr_samples": nbr_samples} for r in rows])
    return root


@pytest.mark.parametrize("keep, nbr_samples", [(5, 12), (12, 9)])
def test_nbr_samples_that_disagrees_with_the_chain_is_refused(tmp_path, capsys, keep, nbr_samples):
    """D6: a scene cut to 5 samples with nbr_samples left at 12 raised IndexError; a count below the
    chain's built fewer sequences than the scene has, silently."""
    root = _cut_scene(tmp_path, keep, nbr_samples)
    pattern = (rf"scene scene-0001 \(tok-scene-0001\): scene\.json says nbr_samples = {nbr_samples}, but its chain "
               rf"of samples from first_sample_token has {keep}")
    one_line_error(capsys, build_args(root, tmp_path / "out"), pattern)
    assert main(build_args(root, tmp_path / "skip", "--skip-bad")) == 0
    summary = json.loads((tmp_path / "skip" / "build_summary.json").read_text())
    assert summary["sequences_written"] == 0 and "nbr_samples" in summary["skipped"][0]["reason"]


def test_chain_of_samples_that_loops_is_refused(tmp_path, capsys):
    """D7: a `next` token pointing back into the chain made the build walk it forever."""
    root = _cut_scene(tmp_path, 12, 12)
    edit_table(root, "sample", lambda rows: [{**r, "next": "scene-0001-s2"} if r["token"] == "scene-0001-s11" else r
                                             for r in rows])
    one_line_error(capsys, build_args(root, tmp_path / "out"),
                   r"scene scene-0001: its chain of samples comes back to sample scene-0001-s2")


def test_whole_tiny_world_still_builds_every_sequence(built):
    """The checks refuse nothing of a sound dataset: both sequences, nothing skipped."""
    summary = json.loads((built / "build_summary.json").read_text())
    assert (summary["sequences_written"], summary["sequences_skipped"]) == (2, 0)
    assert np.isfinite(summary["seconds"])
