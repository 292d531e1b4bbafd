from cam4docc.viz.tables import UNDEFINED, all_tables, evaluation_report, horizon_table, task_table, vpq_table


def _result(task, gmo, gso=None, vpq=None):
    classes = {"GMO": gmo} if gso is None else {"GMO": gmo, "GSO": gso, "mean": (gmo + gso) / 2}
    def shift(v, d):
        return None if v is None else v - d  # None = undefined, as evaluate() reports it
    r = {"task": task, "IoU_c": classes, "IoU_f": {k: shift(v, 1) for k, v in classes.items()},
         "wIoU_f": {k: shift(v, 0.5) for k, v in classes.items()}, "horizons_s": [0.5, 1.0, 1.5, 2.0],
         "IoU_per_step": {k: [shift(v, 0.25 * s) for s in range(1, 5)] for k, v in classes.items()}}
    if vpq is not None:
        r["VPQ"] = vpq
    return r


RESULTS = {
    "OCFNet (tiny)": {1: _result(1, 20.0, vpq=10.0), 3: _result(3, 18.0, 30.0)},
    "static-oracle": {1: _result(1, 90.0, vpq=None), 3: _result(3, 85.0, 99.0)},
}


def test_task_tables_have_one_row_per_method_and_the_paper_columns():
    text = task_table(RESULTS, 1)
    lines = text.splitlines()
    assert lines[0] == "Task 1: inflated GMO"
    assert "IoU_f (2.0 s)" in lines[2] and "IoU~_f" in lines[2]
    assert "| OCFNet (tiny)" in text and "20.00" in text and "19.00" in text and "19.50" in text
    assert lines[2].rstrip(" |").endswith("motion gain GMO")
    moving = {**_result(1, 20.0), "motion_gain": {"GMO": 1.25}, "held_IoU_f": {"GMO": 15.2}, "sequences": 3}
    assert task_table({"m": {1: moving}}, 1).splitlines()[-1].rstrip(" |").endswith("1.25")
    assert "held still (motion gain = IoU_f / this): GMO 15.20" in evaluation_report({"m": moving})
    text3 = task_table(RESULTS, 3)
    row = next(line for line in text3.splitlines() if line.startswith("| static-oracle"))
    cells = [c.strip() for c in row.strip("|").split("|")][1:]
    assert cells == ["85.00", "99.00", "92.00", "84.00", "98.00", "91.00", "84.50", UNDEFINED]  # no motion gain here


def test_horizon_vpq_and_missing_entries():
    text = horizon_table(RESULTS)
    assert "task 1 0.5 s" in text and "task 1 2.0 s" in text and "task 2" not in text
    assert "19.75" in text and "19.00" in text
    vpq = vpq_table(RESULTS, 1)
    assert "OCFNet (tiny)" in vpq and "10.00" in vpq and "static-oracle" not in vpq
    everything = all_tables({"a": {2: _result(2, None)}})
    assert "Task 2" in everything and UNDEFINED in everything and "3D instance" not in everything
