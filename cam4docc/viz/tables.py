"""The paper's comparison tables from ``engine.evaluate.evaluate`` results: the one renderer of
``cam4docc eval``, the demo and the benchmarks.

Markdown (GitHub pipe tables), so the same text reads in a terminal and renders in report.md.
Values are percentages as ``evaluate`` returns them; ``UNDEFINED`` marks a value that is not
defined (a class absent from both ground truth and forecast) or was not run.
"""

from __future__ import annotations

from typing import Any, Mapping

from cam4docc.tasks import GMO_ONLY_TASKS, TASKS

#: results[method][task] -> an evaluate() result (or missing)
Results = Mapping[str, Mapping[int, Mapping[str, Any]]]
UNDEFINED = "n/a"


def cell(value: float | None) -> str:
    """A percentage with two decimals, or ``UNDEFINED``."""
    return UNDEFINED if value is None else f"{value:.2f}"


def _seconds(value: float) -> str:
    return f"{value:.1f} s"


def markdown(header: list[str], rows: list[list[str]]) -> str:
    """A pipe table: the first column left-aligned, the others right-aligned."""
    widths = [max([len(h)] + [len(r[i]) for r in rows]) for i, h in enumerate(header)]

    def line(cells: list[str]) -> str:
        padded = [c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths))]
        return "| " + " | ".join(padded) + " |"

    rule = "|" + "|".join(("-" * (w + 1) + ":") if i else ("-" * (w + 2)) for i, w in enumerate(widths)) + "|"
    return "\n".join([line(header), rule] + [line(r) for r in rows])


def _horizon(results: Results, task: int) -> str:
    for per_task in results.values():
        if task in per_task and per_task[task].get("horizons_s"):
            return _seconds(per_task[task]["horizons_s"][-1])
    return "Nf"


def task_table(results: Results, task: int) -> str:
    """The task's table: IoU_c, IoU_f (at the last horizon), IoU~_f for GMO (tasks 1, 2), or
    GMO / GSO / mean for IoU_c and IoU_f and GMO IoU~_f (tasks 3, 4), as in the paper; then the
    GMO motion gain (IoU_f over that of the method's own t = 0 forecast held still, a ratio;
    ``cam4docc.metrics.motion``)."""
    horizon = _horizon(results, task)
    if TASKS[task].gmo_only:
        header = ["approach", "IoU_c", f"IoU_f ({horizon})", "IoU~_f"]
        columns = [("IoU_c", "GMO"), ("IoU_f", "GMO"), ("wIoU_f", "GMO")]
    else:
        header = ["approach", "IoU_c GMO", "IoU_c GSO", "IoU_c mean", f"IoU_f ({horizon}) GMO", "IoU_f GSO",
                  "IoU_f mean", "IoU~_f GMO"]
        columns = [(key, c) for key in ("IoU_c", "IoU_f") for c in ("GMO", "GSO", "mean")] + [("wIoU_f", "GMO")]
    header.append("motion gain GMO")
    columns.append(("motion_gain", "GMO"))
    rows = [[method] + [cell(_v11(per_task[task], key).get(c)) for key, c in columns]
            for method, per_task in results.items() if task in per_task]
    return f"{TASKS[task].heading}\n\n" + markdown(header, rows)


def category_table(results: Results, task: int) -> str:
    """Per GMO category (eight-class results, ``gmo_classes`` "eight"): IoU_c, IoU_f (at the last
    horizon) and IoU~_f of each category, their mean over the defined categories, GSO (tasks 3, 4)
    and the union of the eight (one-class GMO, comparable with V1.1 results); a row per method and
    class. With VPQ, each category's VPQ (``metrics.vpq_categories``) and the union's."""
    horizon = _horizon(results, task)
    scored = {method: per_task[task] for method, per_task in results.items()
              if task in per_task and per_task[task].get("gmo_classes") == "eight"}
    with_vpq = any("VPQ_per_category" in result for result in scored.values())
    header = ["approach", "class", "IoU_c", f"IoU_f ({horizon})", "IoU~_f"] + (["VPQ"] if with_vpq else [])
    rows = []
    for method, result in scored.items():
        names = [n for n in result.get("classes", []) if n != "GSO"]
        names += ["mean"] + [n for n in result.get("classes", []) if n == "GSO"] + ["GMO"]
        vpq = {**result.get("VPQ_per_category", {}), "GMO": result.get("VPQ")}
        for name in names:
            label = {"mean": "mean (categories)", "GMO": "GMO (union)"}.get(name, name)
            row = [method, label] + [cell(result.get(key, {}).get(name)) for key in ("IoU_c", "IoU_f", "wIoU_f")]
            rows.append(row + ([cell(vpq.get(name))] if with_vpq else []))
    return f"{TASKS[task].heading}: per GMO category\n\n" + markdown(header, rows)


def _v11(result: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    """``result[key]``, or for an eight-class result its one-class (V1.1) figures where it has them."""
    return result.get("one_class", {}).get(key) or result.get(key, {})


def horizon_table(results: Results, tasks: tuple[int, ...] = GMO_ONLY_TASKS) -> str:
    """GMO IoU at each future horizon (the paper's per-horizon table), one column block per task."""
    tasks = tuple(t for t in tasks if any(t in per_task for per_task in results.values()))
    header, rows = ["approach"], []
    horizons = {}
    for task in tasks:
        horizons[task] = next(per_task[task]["horizons_s"] for per_task in results.values() if task in per_task)
        header += [f"task {task} {_seconds(h)}" for h in horizons[task]]
    for method, per_task in results.items():
        if not any(task in per_task for task in tasks):
            continue
        row = [method]
        for task in tasks:
            steps = per_task[task]["IoU_per_step"]["GMO"] if task in per_task else [None] * len(horizons[task])
            row += [cell(v) for v in steps]
        rows.append(row)
    return "GMO IoU per future horizon\n\n" + markdown(header, rows)


def vpq_table(results: Results, task: int = 1) -> str:
    """3D instance prediction: VPQ of each method that wrote instance ids (task ``task``), and
    VPQ_t per output frame t = 0..Nf."""
    scored = {method: per_task[task] for method, per_task in results.items()
              if task in per_task and "VPQ" in per_task[task]}
    steps = max((len(r.get("VPQ_per_step", [])) for r in scored.values()), default=0)
    header = ["approach", "VPQ"] + [f"VPQ_{t}" for t in range(steps)]
    rows = [[method, cell(r["VPQ"])] + [cell(v) for v in r.get("VPQ_per_step", [None] * steps)]
            for method, r in scored.items()]
    return f"3D instance prediction (task {task})\n\n" + markdown(header, rows)


def all_tables(results: Results) -> str:
    """Every table that has at least one result, separated by blank lines."""
    tasks = sorted({task for per_task in results.values() for task in per_task})
    parts = [task_table(results, task) for task in tasks]
    parts += [category_table(results, task) for task in tasks
              if any(per_task.get(task, {}).get("gmo_classes") == "eight" for per_task in results.values())]
    parts.append(horizon_table(results, tuple(tasks)))
    vpq_tasks = [t for t in tasks if any("VPQ" in per_task.get(t, {}) for per_task in results.values())]
    parts += [vpq_table(results, t) for t in vpq_tasks]
    return "\n\n".join(parts)


def evaluation_report(results: Mapping[str, Mapping[str, Any]]) -> str:
    """What ``cam4docc eval`` prints for one task: ``results`` maps a method (a table row) to its
    ``evaluate`` result; the tables, then per method what was scored and how."""
    tables = all_tables({method: {result["task"]: result} for method, result in results.items()})
    lines = []
    for method, result in results.items():
        line = (f"{method}: {result['sequences']} sequences, {result.get('missing', 0)} missing (counted as empty); "
                f"undefined per-class step IoUs (class absent in ground truth and forecast): "
                f"{result.get('undefined', 0)}")
        if result.get("held_IoU_f"):
            held = ", ".join(f"{name} {cell(value)}" for name, value in result["held_IoU_f"].items())
            line += f"; IoU_f of its t = 0 forecast held still (motion gain = IoU_f / this): {held}"
        if "VPQ" in result:
            options = result.get("VPQ_options", {})
            line += (f"; VPQ: IoU > {options.get('iou_threshold', 0.2):g}, "
                     f"normalisation {options.get('normalisation', 'mean')}")
        lines.append(line)
    return tables + "\n\n" + "\n".join(lines)
