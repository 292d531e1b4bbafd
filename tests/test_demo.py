import json
from pathlib import Path

import pytest

from cam4docc import demo
from cam4docc.cli import main


def test_training_plan_shares_models_per_gmo_label_kind():
    assert demo.training_tasks((1, 2, 3, 4), has_fine=True, per_task=False) == {3: [1, 3], 4: [2, 4]}
    assert demo.training_tasks((1, 2, 3, 4), has_fine=True, per_task=True) == {1: [1], 2: [2], 3: [3], 4: [4]}
    assert demo.training_tasks((1, 2), has_fine=True, per_task=False) == {1: [1], 2: [2]}
    assert demo.training_tasks((1, 3, 4), has_fine=False, per_task=False) == {1: [1]}  # boxes only: task 1


def test_methods_are_data_driven():
    methods = demo.learned_methods()
    assert methods[0] == ("OCFNet (tiny)", "tiny")
    assert all(preset.startswith("baselines/") for _, preset in methods[1:])
    assert ("Static world (tiny)", "baselines/static_world") in methods  # the comparison the demo is for
    assert set(demo.reference_kinds()) == {"static-oracle", "constant-velocity"}


def test_bad_arguments_and_a_foreign_out_folder_are_refused(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--frames", "3"]) == 2
    assert "--frames" in capsys.readouterr().err
    (tmp_path / "mine.txt").write_text("keep me")
    assert main(["demo", "--out", str(tmp_path), "--minutes", "1"]) == 2
    assert "not empty" in capsys.readouterr().err and (tmp_path / "mine.txt").is_file()
    assert main(["demo", "--out", str(tmp_path), "--method", "no-preset"]) == 2


def test_demo_end_to_end_at_a_tiny_size(tmp_path, capsys):
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--minutes", "3", "--scenes", "2", "--frames", "7", "--tasks", "1",
            "--grid-half-width", "12.8", "--image-size", "36", "64", "--max-steps", "1", "--figures", "1",
            "--workers", "1"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "Task 1: inflated GMO" in printed and "| OCFNet (tiny)" in printed and "3D instance prediction" in printed
    record = json.loads((out / "demo.json").read_text())
    assert [run["method"] for run in record["runs"]] == ["OCFNet (tiny)", "Static world (tiny)"]
    assert all(run["status"] in ("finished", "time_limit") for run in record["runs"])
    assert set(record["results"]) == {"OCFNet (tiny)", "Static world (tiny)", "static-oracle (reference)",
                                      "constant-velocity (reference)"}
    oracle = record["results"]["static-oracle (reference)"]["1"]
    assert oracle["IoU_c"]["GMO"] == pytest.approx(100.0)  # the oracle copies the present: exact at t = 0
    assert oracle["sequences"] == record["sequences"]["val"] == 1
    report = (out / "report.md").read_text()
    assert "| OCFNet (tiny) | 1 |" in report and "figures/" in report
    figure = next(iter(record["figures"].values()))
    assert figure["forecaster"] == "OCFNet (tiny)" and len(list((out / "figures").glob("*.gif"))) == 1
    for path in (out / "demo_config.yaml", out / "results" / "ocfnet-tiny_task1.json", figure["figure"], figure["gif"]):
        assert Path(path).is_file()


def test_a_task3_reference_forecast_scores_task1_exactly_like_a_task1_one(tmp_path):
    """The demo scores task 1 on task-3 forecasts (and 2 on 4): their GMO voxels must be the same."""
    from test_viz import SEQ, write_root

    from cam4docc.engine.evaluate import evaluate
    from cam4docc.engine.reference import predict_reference

    root = tmp_path / "built"
    write_root(root)
    for kind in demo.reference_kinds():
        for own, shared in ((1, 3), (2, 4)):
            predict_reference(root, tmp_path / kind / str(own), kind, own, progress=False)
            predict_reference(root, tmp_path / kind / str(shared), kind, shared, progress=False)
            a = evaluate(root, tmp_path / kind / str(own), own, vpq=True, progress=False)
            b = evaluate(root, tmp_path / kind / str(shared), own, vpq=True, progress=False)
            assert a["sequences"] == b["sequences"] == 1 and SEQ not in a["missing_ids"]
            for key in ("IoU_c", "IoU_f", "wIoU_f", "IoU_per_step"):
                assert a[key] == b[key], (kind, own, key)
            assert a["VPQ"] == b["VPQ"]
