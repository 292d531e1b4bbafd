"""Fault injection into what predict / eval / ocfnet-star / train read (docs/failure-modes.md,
cases R*): broken files give one line naming the file; silent mixes and bad options are refused."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from fault_helpers import build_args, copy, one_line_error, write_source

from cam4docc import io
from cam4docc.cli import main

VAL = "scene-0002_0002"  # the val sequence


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fault_built")
    assert main(build_args(write_source(folder / "nuscenes"), folder / "built")) == 0
    assert io.read_meta(folder / "built", VAL).instances  # the car is a valid instance
    return folder / "built"


@pytest.fixture(scope="module")
def oracle(built):
    """The static oracle's val forecast (with flow and instances)."""
    pred = built.parent / "oracle"
    assert main(["predict", "--reference", "static-oracle", "--data", str(built), "--out", str(pred)]) == 0
    return pred


def _eval(data, pred, *extra):
    return ["eval", "--data", str(data), "--pred", str(pred), "--task", "1", "--vpq", "--no-progress", *extra]


def _rewrite(path, edit):
    with np.load(path) as npz:
        arrays = {key: npz[key] for key in npz.files}
    edit(arrays)
    np.savez_compressed(path, **arrays)


def _flip(path):
    """Flip one byte in the middle of the (compressed or stored) data of the member every reader needs."""
    with zipfile.ZipFile(path) as archive:
        info = next(i for i in archive.infolist() if i.filename in ("gmo/gaps.npy", "pred/label.npy"))
    with open(path, "rb") as handle:  # the local header's name and extra field lengths
        handle.seek(info.header_offset + 26)
        name_length, extra_length = np.frombuffer(handle.read(4), "<u2")
    data = bytearray(path.read_bytes())
    data[info.header_offset + 30 + int(name_length) + int(extra_length) + info.compress_size // 2] ^= 0xFF
    path.write_bytes(bytes(data))


CORRUPT = {  # case -> (corrupt the file, what the error must say)
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]), "cannot read"),
    "zero bytes": (lambda p: p.write_bytes(b""), "cannot read"),
    "one byte flipped": (_flip, "cannot read"),
}


@pytest.mark.parametrize("which", ["gt", "pred"])
@pytest.mark.parametrize("case", sorted(CORRUPT))
def test_corrupt_npz_is_one_line_naming_it(built, oracle, tmp_path, capsys, which, case):
    """R1-R6: a truncated, empty or bit-flipped ground-truth or prediction file."""
    data, pred = copy(built, tmp_path / "built"), copy(oracle, tmp_path / "pred")
    path = data / "val" / f"{VAL}.npz" if which == "gt" else pred / f"{VAL}.npz"
    corrupt, pattern = CORRUPT[case]
    corrupt(path)
    one_line_error(capsys, _eval(data, pred), rf"{path.name}.*{pattern}")


MALFORMED = {  # case -> (which file, edit its arrays, what the error must say)
    "R7 prediction without pred/label": ("pred", lambda a: a.pop("pred/label"), "no array 'pred/label'"),
    "R8 prediction label shorter than its index": ("pred", lambda a: a.update({"pred/label": a["pred/label"][:-1]}),
                                                   "values for"),
    "R9 labels shorter than their index": ("gt", lambda a: a.update({"gmo/instance": a["gmo/instance"][:-1]}),
                                           "values for"),
    "R10 255 in a prediction": ("pred", lambda a: a["pred/label"].__setitem__(0, 255), r"labels \[255\]"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_arrays_are_one_line_naming_the_file(built, oracle, tmp_path, capsys, case):
    data, pred = copy(built, tmp_path / "built"), copy(oracle, tmp_path / "pred")
    which, edit, pattern = MALFORMED[case]
    path = data / "val" / f"{VAL}.npz" if which == "gt" else pred / f"{VAL}.npz"
    _rewrite(path, edit)
    one_line_error(capsys, _eval(data, pred), rf"{path.name}.*{pattern}")


def test_nan_flow_in_a_prediction_is_refused_by_its_readers(oracle, tmp_path):
    """R11: every reader of the flow refuses it (eval, which scores no flow, does not read it)."""
    pred = copy(oracle, tmp_path / "pred")
    _rewrite(pred / f"{VAL}.npz", lambda a: a["pred/flow"].__setitem__(0, np.nan))
    with pytest.raises(io.LabelFormatError, match=rf"{VAL}\.npz: 1 voxels with a non-finite flow"):
        io.read_sparse_prediction(pred, VAL)


@pytest.mark.parametrize("edit, pattern", [
    (lambda index: {k: v for k, v in index.items() if k != "grid"}, r"index\.json: malformed index"),  # R12
    (lambda index: [index], r"index\.json: expected a JSON object"),  # R13 a list
])
def test_broken_index_is_one_line(built, oracle, tmp_path, capsys, edit, pattern):
    data = copy(built, tmp_path / "built")
    (data / "index.json").write_text(json.dumps(edit(json.loads((built / "index.json").read_text()))))
    one_line_error(capsys, _eval(data, oracle), pattern)


def test_unfinished_build_is_refused_unless_allowed(built, oracle, tmp_path, capsys):
    """R14-R15: no build_summary.json (the build stopped), or a summary that lists failures."""
    data = copy(built, tmp_path / "built")
    (data / "build_summary.json").unlink()
    for argv in (
        _eval(data, oracle),
        ["predict", "--reference", "static-oracle", "--data", str(data), "--out", str(tmp_path / "p")],
        ["train", "--data", str(data), "--out", str(tmp_path / "t")],
    ):
        one_line_error(capsys, argv, "build did not finish.*--allow-partial")
    assert main(_eval(data, oracle, "--allow-partial")) == 0
    summary = json.loads((built / "build_summary.json").read_text())
    summary["skipped"] = [{"scene": "scene-0003", "sequences": 2, "ids": ["a", "b"], "reason": "bad"}]
    (data / "build_summary.json").write_text(json.dumps(summary))
    one_line_error(capsys, _eval(data, oracle), "skipped 2 sequences with bad input")


def test_prediction_folders_are_never_mixed(built, oracle, tmp_path, capsys):
    """R16-R17: another method into a folder is refused (or --overwrite replaces it); a folder
    whose files come from two writers is not scored."""
    pred = copy(oracle, tmp_path / "pred")
    reference = ["predict", "--data", str(built), "--out", str(pred), "--reference", "constant-velocity"]
    one_line_error(capsys, reference, "holds forecasts of method reference, reference static-oracle")
    assert main(reference + ["--overwrite"]) == 0
    assert io.predictions.read_writer(pred)["reference"] == "constant-velocity"
    assert main(["predict", "--data", str(built), "--out", str(tmp_path / "all"), "--reference", "static-oracle",
                 "--split", "train"]) == 0
    mixed = copy(oracle, tmp_path / "mixed")
    (mixed / "scene-0001_0002.npz").write_bytes((pred / f"{VAL}.npz").read_bytes())  # constant velocity's
    one_line_error(capsys, _eval(built, mixed, "--split", "all"), "forecasts of different writers are mixed")


@pytest.mark.parametrize("argv, pattern", [
    (["--ckpt", "x.ckpt", "--reference", "static-oracle"], "--ckpt or --reference, not both"),  # R18
    (["--reference", "static-oracle", "--split", "nosuch"], r"--split 'nosuch'.*splits: train, val"),  # R19
    (["--reference", "static-oracle", "--split", "../val"], r"--split: '\.\./val'"),  # R20
])
def test_predict_refuses_bad_options(built, tmp_path, capsys, argv, pattern):
    one_line_error(capsys, ["predict", "--data", str(built), "--out", str(tmp_path / "p"), *argv], pattern)
    assert not (tmp_path / "p").exists()


@pytest.mark.parametrize("argv, pattern", [
    (["--vpq-threshold", "1.5"], r"threshold must be in \[0, 1\)"),  # R21
    (["--vpq-threshold", "-1"], r"threshold must be in \[0, 1\)"),  # R22
])
def test_eval_refuses_bad_options(built, oracle, capsys, argv, pattern):
    one_line_error(capsys, _eval(built, oracle, *argv), pattern)


def test_json_checked_writable_before_the_work(built, oracle, tmp_path, capsys):
    """R23: the result is not lost after the table: the unwritable --json is refused first."""
    (tmp_path / "file").write_text("")
    one_line_error(capsys, _eval(built, oracle, "--json", str(tmp_path / "file" / "r.json")), "--json .*cannot write")
    one_line_error(capsys, _eval(built, oracle, "--json", str(tmp_path)), "--json .*is a folder")


def test_ocfnet_star_refuses_nan_flow(built, oracle, tmp_path, capsys):
    """R24: NaN in PowerBEV-3D's flow files is refused (it made VPQ fall silently)."""
    powerbev = copy(oracle, tmp_path / "powerbev")
    _rewrite(powerbev / f"{VAL}.npz", lambda a: a["pred/flow"].__setitem__(slice(0, 5), np.nan))
    one_line_error(
        capsys,
        [
            "ocfnet-star",
            "--ocfnet",
            str(oracle),
            "--powerbev",
            str(powerbev),
            "--out",
            str(tmp_path / "star"),
            "--data",
            str(built),
        ],
        rf"powerbev/{VAL}\.npz: 5 voxels .*non-finite",
    )
    one_line_error(capsys, ["ocfnet-star", "--ocfnet", str(oracle), "--powerbev", str(oracle), "--out",
                            str(tmp_path / "star"), "--data", str(built)], "must be three folders")


def test_sequence_id_is_a_name_not_a_pattern(built):
    """R25: a glob character in `viz --sequence` is taken literally."""
    with pytest.raises(io.LabelFormatError, match=r"no scene-000\*\.npz"):
        io.labels.sequence_path(built, "scene-000*")


@pytest.mark.parametrize("override, pattern", [
    ("trainer=5", r"trainer is a section of options"),  # R26
    ("optim.lr=[1", r"cannot parse the value"),  # R27
])
def test_train_config_errors_are_one_line(built, tmp_path, capsys, override, pattern):
    one_line_error(capsys, ["train", "--data", str(built), "--out", str(tmp_path / "t"), override], pattern)


def test_yaml_whose_base_is_itself(built, tmp_path, capsys):
    """R28: `base:` pointing back at the file itself was a RecursionError."""
    (tmp_path / "loop.yaml").write_text("base: loop.yaml\ntask: 1\n")
    one_line_error(capsys, ["train", "--config", str(tmp_path / "loop.yaml"), "--data", str(built)],
                   r"loop\.yaml: its base: chain comes back to itself")


def test_nan_lidar_is_refused_naming_the_file(built, tmp_path):
    """R29: an all-NaN LiDAR file trained silently with depth loss 0."""
    from cam4docc.data import DataConfig, DataError, InputSpec, OccupancyDataset
    from cam4docc.sources.nuscenes import CAMERA_CHANNELS

    raw = copy(built.parent / "nuscenes", tmp_path / "nuscenes")
    present = next(f for f in io.read_meta(built, VAL).frames if f.t == 0)
    np.full((10, 5), np.nan, np.float32).tofile(raw / present.lidar_path)
    spec = InputSpec((32, 64), CAMERA_CHANNELS, 2, 4, 4)
    dataset = OccupancyDataset(built, "val", 1, spec, DataConfig(dataroot=str(raw), augment=False))
    with pytest.raises(DataError, match=r"scene-0002-s2\.pcd\.bin: 10 of 10 LiDAR points are not finite"):
        dataset[0]


def test_nan_pose_in_metadata_is_refused(built, tmp_path):
    """R30: a NaN pose in a sequence's metadata (the build checks the dataset's own poses)."""
    from cam4docc.data import DataConfig, DataError, InputSpec, OccupancyDataset
    from cam4docc.sources.nuscenes import CAMERA_CHANNELS

    data = copy(built, tmp_path / "built")
    path = data / "val" / f"{VAL}.json"
    meta = json.loads(path.read_text())
    meta["frames"][0]["present_from_lidar"][0][3] = float("nan")
    path.write_text(json.dumps(meta))
    dataset = OccupancyDataset(data, "val", 1, InputSpec((32, 64), CAMERA_CHANNELS, 2, 4, 4), DataConfig(augment=False))
    with pytest.raises(DataError, match=f"sequence '{VAL}': non-finite poses"):
        dataset[0]
