import json
import re
from pathlib import Path

import pytest

from cam4docc.cli import main
from cam4docc.demo.methods import BUILTIN_METHODS, DEFAULT_METHOD_KEYS, NOT_DEFAULT, learned_methods, training_tasks
from cam4docc.demo.pipeline import reference_kinds
from cam4docc.demo.report import demo_tables
from cam4docc.errors import UserError


def test_training_plan_shares_models_per_gmo_label_kind():
    assert training_tasks((1, 2, 3, 4), has_fine=True, per_task=False) == {3: [1, 3], 4: [2, 4]}
    assert training_tasks((1, 2, 3, 4), has_fine=True, per_task=True) == {1: [1], 2: [2], 3: [3], 4: [4]}
    assert training_tasks((1, 2), has_fine=True, per_task=False) == {1: [1], 2: [2]}
    assert training_tasks((1, 3, 4), has_fine=False, per_task=False) == {1: [1]}  # boxes only: task 1


def test_the_paper_methods_are_built_in_and_the_costly_ones_are_left_out_with_a_reason():
    from cam4docc.engine.config import load_experiment

    methods = learned_methods()
    assert [m.name for m in methods] == ["OCFNet-dagger", "PowerBEV-3D", "OpenOccupancy-C (static world)"]
    assert [m.name for m in methods if m.vpq] == ["OCFNet-dagger", "PowerBEV-3D"]
    assert [m.key for m in methods if m.gmo_only] == ["powerbev3d"]
    assert [m.name for m in methods if not m.flow] == ["OpenOccupancy-C (static world)"]  # zero flow: no instances
    for key in ("spc", "ocfnet", "occprophet"):
        assert key not in DEFAULT_METHOD_KEYS and NOT_DEFAULT[key]
    everything = learned_methods(tuple(m.key for m in BUILTIN_METHODS))
    assert [m.name for m in everything] == ["OCFNet-dagger", "PowerBEV-3D", "OccProphet", "OCFNet (1/6 data)",
                                            "OpenOccupancy-C (static world)", "SPC"]
    for method in BUILTIN_METHODS:  # every preset and stage override resolves
        for stage in method.stages or ((),):
            experiment = load_experiment(method.preset, list(method.overrides) + list(stage))
            assert experiment.model.name in ("ocfnet", "powerbev", "occprophet", "static_world", "spc")
    assert load_experiment("tiny", ["data.subset_fraction=0.1667"]).data.subset_fraction == pytest.approx(
        1 / 6, abs=1e-3
    )
    assert [m.name for m in learned_methods(("spc", "ocfnet-dagger"))] == ["OCFNet-dagger", "SPC"]
    with pytest.raises(UserError, match="unknown"):
        learned_methods(("ocfnet-tiny",))
    assert set(reference_kinds()) == {"static-oracle", "constant-velocity"}


def test_ocfnet_star_appears_only_in_the_instance_table():
    def result(task, iou, vpq=None):
        r = {"IoU_c": {"GMO": iou, "mean": iou}, "IoU_f": {"GMO": iou, "mean": iou},
             "wIoU_f": {"GMO": iou, "mean": iou}, "IoU_per_step": {"GMO": [iou] * 4}, "horizons_s": [0.5, 1, 1.5, 2]}
        return {**r, **({"VPQ": vpq} if vpq is not None else {})}

    results = {"PowerBEV-3D": {1: result(1, 10.0, 5.0)}, "OCFNet-dagger": {1: result(1, 20.0, 6.0)},
               "OCFNet*": {1: result(1, 20.0, 7.0)}, "OpenOccupancy-C (static world)": {1: result(1, 3.0)}}
    tables = demo_tables(results, instance_only={"OCFNet*"})
    occupancy, instance = tables.split("3D instance prediction")
    assert "OCFNet*" not in occupancy and "| OCFNet*" in instance and "7.00" in instance
    assert "OpenOccupancy-C" in occupancy and "OpenOccupancy-C" not in instance


def test_bad_arguments_and_a_foreign_out_folder_are_refused(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--frames", "3"]) == 2
    assert "--frames" in capsys.readouterr().err
    (tmp_path / "mine.txt").write_text("keep me")
    assert main(["demo", "--out", str(tmp_path), "--minutes", "1"]) == 2
    assert "not empty" in capsys.readouterr().err and (tmp_path / "mine.txt").is_file()
    assert main(["demo", "--out", str(tmp_path), "--method", "no-preset"]) == 2


def test_demo_end_to_end_at_a_tiny_size(tmp_path, capsys):
    out = tmp_path / "demo"
    # The two methods OCFNet* is formed from (the other built-ins run the same code path).
    args = ["demo", "--out", str(out), "--minutes", "3", "--scenes", "2", "--frames", "7", "--tasks", "1",
            "--grid-half-width", "12.8", "--image-size", "36", "64", "--max-steps", "1", "--figures", "1",
            "--workers", "1", "demo.occ3d_frames=12", "--methods", "ocfnet-dagger", "powerbev3d"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    check_occ3d_section(out, printed)
    assert "Task 1: inflated GMO" in printed and "| OCFNet-dagger" in printed and "3D instance prediction" in printed
    record = json.loads((out / "demo.json").read_text())
    assert [run["method"] for run in record["runs"]] == ["OCFNet-dagger", "PowerBEV-3D"]
    assert all(run["status"] in ("finished", "time_limit") for run in record["runs"])
    assert record["steps_per_run"] == 1 and [run["steps"] for run in record["runs"]] == [1, 1]  # the same for all
    assert set(record["step_seconds"]) == {"OCFNet-dagger", "PowerBEV-3D"}
    assert list(record["results"]) == ["PowerBEV-3D", "OCFNet-dagger", "OCFNet*", "static-oracle (reference)",
                                       "constant-velocity (reference)"]
    assert all("VPQ" in per_task["1"] for per_task in record["results"].values())
    star = record["results"]["OCFNet*"]["1"]
    for key in ("IoU_c", "IoU_f", "wIoU_f"):  # OCFNet*'s occupancy is OCFNet-dagger's
        assert star[key] == record["results"]["OCFNet-dagger"]["1"][key]
    assert record["ocfnet_star"]["sequences"] == 1
    tables = printed[printed.index("Task 1: inflated GMO"):]
    assert "OCFNet*" not in tables.split("3D instance prediction")[0] and "| OCFNet*" in tables
    assert (out / "results" / "ocfnet-star_task1.json").is_file()
    oracle = record["results"]["static-oracle (reference)"]["1"]
    assert oracle["IoU_c"]["GMO"] == pytest.approx(100.0)  # the oracle copies the present: exact at t = 0
    assert oracle["sequences"] == record["sequences"]["val"] == 1
    report = (out / "report.md").read_text()
    for method in ("OCFNet-dagger", "PowerBEV-3D"):  # a training-runs row: method, task 1
        assert re.search(rf"\| {method} +\| +1 \|", report), method
    assert "figures/" in report
    assert "Not run: SPC" in report and "Not run: OpenOccupancy-C" not in report  # chosen out by --methods
    figure = next(iter(record["figures"].values()))
    assert figure["forecaster"] == "OCFNet-dagger" and len(list((out / "figures").glob("*.gif"))) == 1
    for path in (
        out / "demo_config.yaml",
        out / "results" / "ocfnet-dagger_task1.json",
        figure["figure"],
        figure["gif"],
    ):
        assert Path(path).is_file()
    page = (out / "report.html").read_text()  # the same tables, then the viewer of the figured sequence
    assert "<table>" in page and "OCFNet-dagger" in page and 'id="cam4docc-data"' in page and figure["sequence"] in page


def check_occ3d_section(out, printed):
    """The demo's "Occ3D protocol" section: its world (2 scenes x 12 key frames: 2 windows each),
    the table of both tracks (occupancy input, camera input), the tracks line, the report section,
    the figure."""
    from cam4docc.zoo import list_entries
    from cam4docc.zoo.occ3d import ENTRY, PROTOCOL
    from cam4docc.zoo.occ3d_camera import camera_entries

    table = printed[printed.index("Occ3D-nuScenes forecasting"):]
    zoo_shipped = ENTRY in {entry.name for entry in list_entries(protocol=PROTOCOL)}
    camera_rows = [f"{entry.provenance['method']} (zoo)" for entry in camera_entries()]  # OCFNet, OccProphet
    assert "2 windows of val" in table and "tracks: occupancy input" in table
    assert ("camera input (the six cameras of the input frames, as OccWorld-D / PreWorld): "
            + (", ".join(camera_rows) or "none")) in table
    rows = ["copy-present", "constant-velocity", "occupancy extrapolation", "Occ3D forecaster"] + [
        "Occ3D forecaster (zoo)"] * zoo_shipped + camera_rows
    for row in rows:
        assert re.search(rf"^{re.escape(row)} +\|( +\d+\.\d\d){{4}} \|( +\d+\.\d\d){{4}}$", table, re.M), row
    occ3d = json.loads((out / "demo.json").read_text())["occ3d"]
    assert occ3d["world"]["windows"] == {"train": 2, "val": 2} and occ3d["train"]["steps"] == 1  # --max-steps 1
    assert list(occ3d["results"]) == rows and all(r["windows"] == 2 for r in occ3d["results"].values())
    copy, moved = occ3d["results"]["copy-present"], occ3d["results"]["constant-velocity"]
    # the synthetic world of seed 0 (deterministic, any CPU): 72.89 against 44.89 (mean mIoU)
    assert moved["mIoU"]["mean"] > copy["mIoU"]["mean"] + 10
    if zoo_shipped:  # trained on a world of seed 7, it beats copying the present: 66.22 / 84.25 vs 44.89 / 58.51
        zoo = occ3d["results"]["Occ3D forecaster (zoo)"]
        assert zoo["mIoU"]["mean"] > copy["mIoU"]["mean"] and zoo["IoU"]["mean"] > copy["IoU"]["mean"]
    assert (out / "results" / "occ3d.json").is_file() and Path(occ3d["figure"]).is_file()
    report = (out / "report.md").read_text()
    assert "## Occ3D protocol" in report and "Occ3D forecaster" in report and "Camera track" in report


def test_a_task3_reference_forecast_scores_task1_exactly_like_a_task1_one(tmp_path):
    """The demo scores task 1 on task-3 forecasts (and 2 on 4): their GMO voxels must be the same."""
    from test_viz import SEQ, write_root

    from cam4docc.engine.evaluate import evaluate
    from cam4docc.engine.reference import predict_reference

    root = tmp_path / "built"
    write_root(root)
    for kind in reference_kinds():
        for own, shared in ((1, 3), (2, 4)):
            predict_reference(root, tmp_path / kind / str(own), kind, own, progress=False)
            predict_reference(root, tmp_path / kind / str(shared), kind, shared, progress=False)
            a = evaluate(root, tmp_path / kind / str(own), own, vpq=True, progress=False)
            b = evaluate(root, tmp_path / kind / str(shared), own, vpq=True, progress=False)
            assert a["sequences"] == b["sequences"] == 1 and SEQ not in a["missing_ids"]
            for key in ("IoU_c", "IoU_f", "wIoU_f", "IoU_per_step"):
                assert a[key] == b[key], (kind, own, key)
            assert a["VPQ"] == b["VPQ"]


def test_every_method_gets_the_same_steps_and_the_last_runs_are_dropped_first():
    from cam4docc.demo.budget import RunCost, equal_steps

    runs = [RunCost(1, 1.5, 10.0), RunCost(1, 0.5, 10.0)]
    # 2 set-ups of 15 s + 2 forecasts of 10 s, then (1.5 + 0.5) s per common step
    assert equal_steps(50 + 2 * 100, runs, setup_s=15) == (100, 2)
    assert equal_steps(50 + 2 * 19.9, runs, setup_s=15, min_steps=20) == (43, 1)  # alone: (89.8 - 25) / 1.5 = 43.2
    assert equal_steps(25 + 1.5 * 19, runs, setup_s=15, min_steps=20) == (0, 0)
    assert equal_steps(1e4, [RunCost(4, 1.0, 0.0)], setup_s=100) == (9600, 1)  # SPC: 4 set-ups
    assert equal_steps(1e9, []) == (0, 0)
