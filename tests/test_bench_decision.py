"""The pieces of the decision-rule benchmark (benchmarks/bench_decision.py): the choice of tau, the
table, which zoo entries it sweeps, and that each split is scored once."""

import json

import pytest


@pytest.fixture(scope="module")
def bench(load_benchmark):
    return load_benchmark("bench_decision")


def _row(iou_c, iou_f):
    return {"IoU_c": iou_c, "IoU_f": iou_f, "held_IoU_f": iou_f / 1.5, "motion_gain": 1.5}


def test_choice_is_the_best_mean_of_iou_c_and_iou_f_and_the_smaller_tau_of_a_tie(bench):
    rows = {0.0: _row(20, 10), 0.5: _row(22, 14), 1.0: _row(24, 11)}
    assert bench.choose(rows) == 0.5  # means 15, 18, 17.5: not the best IoU_c alone
    assert bench.choose({1.0: _row(20, 10), 0.5: _row(10, 20)}) == 0.5


def test_table_marks_the_chosen_tau_in_every_world(bench):
    worlds = {"train (choice)": {0.0: _row(20, 10), 0.5: _row(22, 14)}, "val": {0.0: _row(18, 9), 0.5: _row(19, 12)}}
    lines = bench.format_rows("ocfnet-dagger_task1", worlds, 0.5).splitlines()
    assert lines[0] == "ocfnet-dagger_task1 (chosen tau 0.5)"
    assert [line.endswith(" *") for line in lines[2:]] == [False, True, False, True]
    assert lines[3].split()[2:6] == ["0.5", "22.00", "14.00", "9.33"]


def test_default_entries_are_the_shipped_argmax_forecasters(bench):
    from cam4docc import zoo

    names = bench.default_entries()
    assert "ocfnet-dagger_task1" in names and "powerbev3d_task1" not in names
    assert all(zoo.find(name).task == 1 for name in names)


@pytest.mark.parametrize("choose_on, calls", [("val", 2), ("train", 4)])
def test_each_split_is_scored_once_per_tau(bench, monkeypatch, tmp_path, choose_on, calls):
    """``--choose-on val`` makes the choice and the val world the same split: scored once (two
    taus), the JSON still holding both worlds; the default scores train and val."""
    scored = []

    def fake_score(ckpt, built, split, tau, work):
        scored.append((split, tau))
        return _row(20 + tau, 10 + 4 * tau)

    monkeypatch.setattr(bench, "score_split", fake_score)
    out = tmp_path / "decision.json"
    monkeypatch.setattr("sys.argv", ["bench_decision.py", "--world", str(tmp_path), "--checkpoints",
                                     f"mine={tmp_path / 'last.ckpt'}", "--taus", "0,1", "--choose-on", choose_on,
                                     "--json", str(out)])
    bench.main()
    assert len(scored) == calls and len(set(scored)) == calls
    entry = json.loads(out.read_text())["figures"]["entries"]["mine"]
    assert entry["chosen"] == 1.0 and set(entry["sweeps"]) == {f"{choose_on} (choice)", "val"}
