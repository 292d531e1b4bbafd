"""The paper's comparison tables, one row per method, from ``engine.evaluate.evaluate`` results.

Markdown (GitHub pipe tables), so the same text reads in a terminal and renders in report.md.
Values are percentages as ``evaluate`` returns them; ``--`` = not run / not defined.
"""

from __future__ import annotations

from typing import Any, Mapping

TASK_TITLES = {
    1: "Task 1: inflated GMO",
    2: "Task 2: fine-grained GMO",
    3: "Task 3: inflated GMO, fine-grained GSO, free space",
    4: "Task 4: fine-grained GMO, fine-grained GSO, free space",
}

#: results[method][task] -> an evaluate() result (or missing)
Results = Mapping[str, Mapping[int, Mapping[str, Any]]]


def cell(value: float | None) -> str:
    return "--" if value is None else f"{value:.2f}"


def _seconds(value: float) -> str:
    return f"{value:.1f} s"


def _markdown(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    line = lambda cells: "| " + " | ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths))) + " |"
    rule = "|" + "|".join(("-" * (w + 1) + ":") if i else ("-" * (w + 2)) for i, w in enumerate(widths)) + "|"
    return "\n".join([line(header), rule] + [line(r) for r in rows])


def _horizon(results: Results, task: int) -> str:
    for per_task in results.values():
        if task in per_task and per_task[task].get("horizons_s"):
            return _seconds(per_task[task]["horizons_s"][-1])
    return "Nf"


def task_table(results: Results, task: int) -> str:
    """The task's table: IoU_c, IoU_f (at the last horizon), IoU~_f for GMO (tasks 1, 2), or
    GMO / GSO / mean for IoU_c and IoU_f and GMO IoU~_f (tasks 3, 4), as in the paper."""
    horizon = _horizon(results, task)
    rows = []
    if task in (1, 2):
        header = ["approach", "IoU_c", f"IoU_f ({horizon})", "IoU~_f"]
        for method, per_task in results.items():
            r = per_task.get(task)
            if r is not None:
                rows.append([method, cell(r["IoU_c"].get("GMO")), cell(r["IoU_f"].get("GMO")), cell(r["wIoU_f"].get("GMO"))])
    else:
        header = ["approach", "IoU_c GMO", "IoU_c GSO", "IoU_c mean", f"IoU_f ({horizon}) GMO", "IoU_f GSO",
                  "IoU_f mean", "IoU~_f GMO"]
        for method, per_task in results.items():
            r = per_task.get(task)
            if r is not None:
                rows.append([method] + [cell(r[key].get(c)) for key in ("IoU_c", "IoU_f") for c in ("GMO", "GSO", "mean")]
                            + [cell(r["wIoU_f"].get("GMO"))])
    return f"{TASK_TITLES[task]}\n\n" + _markdown(header, rows)


def horizon_table(results: Results, tasks: tuple[int, ...] = (1, 2)) -> str:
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
    return "GMO IoU per future horizon\n\n" + _markdown(header, rows)


def vpq_table(results: Results, task: int = 1) -> str:
    """3D instance prediction: VPQ of each method that wrote instance ids (task ``task``)."""
    rows = [[method, cell(per_task[task].get("VPQ"))] for method, per_task in results.items()
            if task in per_task and "VPQ" in per_task[task]]
    return f"3D instance prediction (task {task})\n\n" + _markdown(["approach", "VPQ"], rows)


def all_tables(results: Results) -> str:
    """Every table that has at least one result, separated by blank lines."""
    tasks = sorted({task for per_task in results.values() for task in per_task})
    parts = [task_table(results, task) for task in tasks]
    if any(t in (1, 2) for t in tasks):
        parts.append(horizon_table(results))
    vpq_tasks = [t for t in tasks if any("VPQ" in per_task.get(t, {}) for per_task in results.values())]
    parts += [vpq_table(results, t) for t in vpq_tasks]
    return "\n\n".join(parts)
