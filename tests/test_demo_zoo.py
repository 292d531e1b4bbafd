"""The demo's zoo rows and thread choice: the zoo's models forecast the demo's own world, the report
says which rows are the zoo's, and a run that trains nothing says so in its last line."""

import json

import pytest

from cam4docc import zoo
from cam4docc.cli import main
from cam4docc.config import GridConfig
from cam4docc.demo.threads import choose_threads, probe_seconds

HALF_WIDTH = 12.8


@pytest.fixture
def tiny_zoo(tmp_path, monkeypatch):
    """A zoo of one static-world entry on the demo test's grid, trained on a world of seed 7."""
    import torch

    from cam4docc.engine.config import load_experiment
    from cam4docc.models import build_model

    config = load_experiment("static_world", ["task=1"])
    config.model.grid = GridConfig((-HALF_WIDTH, -HALF_WIDTH, -5.0), (HALF_WIDTH, HALF_WIDTH, 3.0), 0.2)
    torch.manual_seed(0)
    zoo.save(build_model(config.model), config, "static-world", "OpenOccupancy-C (static world)",
             {"command": "python benchmarks/bench_forecast.py --seed 7", "world": {"seed": 7, "scenes": 2},
              "steps": 3, "minutes": 0.1, "flow": False}, zoo_dir=tmp_path / "zoo")
    zoo.set_decision("static-world_task1", 0.5, {"command": "python benchmarks/bench_decision.py --world w"}, {},
                     tmp_path / "zoo")
    config.model.grid = GridConfig()  # the full 51.2 m grid: no forecast on the test's smaller one
    zoo.save(build_model(config.model), config, "static-world-full-grid", "static world, full grid",
             {"command": "c", "world": {"seed": 7}, "steps": 3, "minutes": 0.1, "flow": False},
             zoo_dir=tmp_path / "zoo")
    monkeypatch.setattr(zoo, "ZOO_DIR", tmp_path / "zoo")
    return tmp_path / "zoo"


def test_zoo_rows_are_scored_beside_and_a_run_that_trains_nothing_says_so(tiny_zoo, tmp_path, capsys):
    out = tmp_path / "demo"
    # 0.1 minutes: no training run fits, every one is skipped; the zoo row is there all the same
    args = ["demo", "--out", str(out), "--minutes", "0.1", "--scenes", "2", "--frames", "7", "--tasks", "1",
            "--grid-half-width", str(HALF_WIDTH), "--image-size", "36", "64", "--figures", "1", "--workers", "1",
            "--methods", "static-world", "--no-reference"]
    assert main(args) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    assert "NO method was trained here" in printed[-1] and "OpenOccupancy-C (static world) (zoo)" in printed[-1]
    assert any(line.startswith("| OpenOccupancy-C (static world) (zoo)") for line in printed)  # a table row
    record = json.loads((out / "demo.json").read_text())
    assert [run["status"] for run in record["runs"]] == ["skipped"]
    row = record["zoo"]["OpenOccupancy-C (static world) (zoo)"]
    assert row["entry"] == "static-world_task1" and row["world_seed"] == 7 and "predict_s_per_sequence" in row
    assert row["logit_adjustment"] == 0.5  # the entry's decision rule, which its forecast used:
    assert "logit_adjustment: 0.5" in (out / "pred" / "zoo" / "static-world_task1" / "config.yaml").read_text()
    result = record["results"]["OpenOccupancy-C (static world) (zoo)"]["1"]
    assert result["motion_gain"]["GMO"] in (1.0, None)  # its future is its present
    assert record["threads"]["threads"] in (1, record["threads"]["cores"])
    assert "grid" in record["zoo"]["static world, full grid (zoo)"]["error"]  # named, not a crash
    report = (out / "report.md").read_text()
    assert "## Model zoo rows" in report and "| static-world_task1 |" in report and "--seed 7" in report
    assert "| 0.5 |" in report and "by: `python benchmarks/bench_decision.py --world w`" in report
    assert "- static world, full grid (zoo): not forecast here: ValueError" in report
    assert next(iter(record["figures"].values()))["forecaster"] == "OpenOccupancy-C (static world) (zoo)"


def test_threads_are_one_unless_more_are_clearly_faster(monkeypatch):
    import cam4docc.demo.threads as threads

    assert probe_seconds(1) > 0
    monkeypatch.setattr(threads, "probe_seconds", lambda n: {1: 1.0, 2: 3.0}[n])  # a busy second core
    assert choose_threads(2)[0] == 1
    monkeypatch.setattr(threads, "probe_seconds", lambda n: {1: 1.0, 2: 0.9}[n])  # not clearly faster
    assert choose_threads(2)[0] == 1
    monkeypatch.setattr(threads, "probe_seconds", lambda n: {1: 1.0, 2: 0.55}[n])
    count, measured = choose_threads(2)
    assert count == 2 and measured["probe_s"] == {"1": 1.0, "2": 0.55}
    assert choose_threads(1)[0] == 1
