"""The learned methods of ``cam4docc demo`` (the paper's rows) and its tables.

``BUILTIN_METHODS``: OCFNet-dagger (all training sequences), OCFNet (a uniform 1/6 of them),
the static world (OpenOccupancy-C), PowerBEV-3D (GMO tasks only) and SPC (4 training stages);
``demo_tables``: tasks 1-4, per horizon and 3D instance prediction, OCFNet* in the last only.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

from cam4docc.errors import UserError


@dataclasses.dataclass(frozen=True)
class Method:
    """A learned method of the demo: its table row, experiment preset and how it is run.

    ``overrides``: dotted config overrides of every training run. ``gmo_only``: trained and
    scored on the GMO-only tasks (``tasks.GMO_ONLY_TASKS``) only, as the paper does for PowerBEV-3D. ``stages``:
    override sets of training stages run in order, each from the previous stage's checkpoint
    (``model.spc.init_from``), sharing the method's time slot; empty = one run. ``flow``:
    forecast flow (and 3D instances). ``vpq``: a row of the instance-prediction table."""

    key: str
    name: str
    preset: str
    overrides: tuple[str, ...] = ()
    gmo_only: bool = False
    stages: tuple[tuple[str, ...], ...] = ()
    flow: bool = True
    vpq: bool = False


#: The demo's learned methods (the paper's rows; "dagger": trained on all training sequences,
#: plain OCFNet on a uniform 1/6 of them), in training order: the ones the instance table
#: needs first, so a tight budget drops the others.
BUILTIN_METHODS = (
    Method("ocfnet-dagger", "OCFNet-dagger", "tiny", vpq=True),
    Method("powerbev3d", "PowerBEV-3D", "baselines/powerbev3d", gmo_only=True, vpq=True),
    # repeat: epochs as long as OCFNet-dagger's, so per-epoch work (precise BN, checkpoint) costs the same
    Method("ocfnet", "OCFNet (1/6 data)", "tiny", ("data.subset_fraction=0.1667", "data.repeat=6"), vpq=True),
    # no flow (its flow is zero by definition), so no instances: it is not a row of the VPQ table
    Method("static-world", "OpenOccupancy-C (static world)", "baselines/static_world", flow=False),
    Method("spc", "SPC", "baselines/spc", flow=False, stages=(
        ("model.spc.stage=depth",), ("model.spc.stage=forecast_range",),
        ("model.spc.stage=forecast_chamfer", "optim.lr=6e-4"), ("model.spc.stage=segment",),
    )),
)
#: Methods trained by default: OCFNet (1/6) and SPC are left out (see ``NOT_DEFAULT``), ``--methods`` adds them.
DEFAULT_METHOD_KEYS = ("ocfnet-dagger", "powerbev3d", "static-world")
#: Why a built-in method is not in the default list (printed in the report).
NOT_DEFAULT = {
    "ocfnet": "left out of the default methods: on the demo world a 1/6 subset is 2 training sequences, and its "
              "runs cost as much as OCFNet-dagger's, so every method would train a third fewer steps in the default "
              "budget (too few for OCFNet to leave 'all free' on 2 cores); add it with --methods ... ocfnet",
    "spc": "left out of the default methods: it trains in 4 stages, i.e. 4 training runs per model, each "
           "paying the set-up (measured on 2 cores, 1 step per stage: 78 s per model vs 25-35 s for a "
           "one-stage method), which a fair share of the default budget cannot pay; add it with --methods ... spc",
}
#: Row order of the tables (the paper's), then OCFNet*, then the reference forecasters.
TABLE_ORDER = ("OpenOccupancy-C (static world)", "SPC", "PowerBEV-3D", "OCFNet (1/6 data)", "OCFNet-dagger")
OCFNET_STAR = "OCFNet*"


def learned_methods(keys: tuple[str, ...] = DEFAULT_METHOD_KEYS) -> list[Method]:
    """The built-in methods named by ``keys`` (``Method.key``), in training order."""
    known = {m.key: m for m in BUILTIN_METHODS}
    unknown = [k for k in keys if k not in known]
    if unknown:
        raise UserError(f"--methods: unknown {', '.join(unknown)}; choose from {', '.join(known)}")
    return [m for m in BUILTIN_METHODS if m.key in keys]


def subset_size(built: Path) -> int:
    """Train sequences in OCFNet's uniform 1/6 subset (on a tiny world: 1-2 sequences)."""
    from cam4docc import io
    from cam4docc.data.dataset import select_subset

    return len(select_subset(io.list_sequences(built, "train"), 0.1667, "uniform"))


def ocfnet_star(built: Path, folder: Path, learned: dict[str, dict[int, Path]], methods: list[Method],
                record: dict[str, Any], log: Callable[[str], None] = print) -> dict[str, dict[int, Path]]:
    """OCFNet* of task 1 from the OCFNet-dagger and PowerBEV-3D task-1 forecasts (the
    supplementary's instance-prediction baseline), written to ``folder``: {OCFNET_STAR: {1: folder}},
    or {} with the reason in ``record["not_run"]`` when either forecast is missing."""
    keys = {m.key: m.name for m in methods}
    if "ocfnet-dagger" not in keys and "powerbev3d" not in keys:
        return {}
    have = [keys.get(k) for k in ("ocfnet-dagger", "powerbev3d")]
    if not all(name and 1 in learned.get(name, {}) for name in have):
        record["not_run"][OCFNET_STAR] = "needs the task-1 forecasts of both OCFNet-dagger and PowerBEV-3D"
        return {}
    from cam4docc.instances.ocfnet_star import combine_ocfnet_star

    log("  OCFNet*: OCFNet-dagger occupancy + PowerBEV-3D flow on their shared GMO voxels (task 1)")
    try:
        combined = combine_ocfnet_star(learned[have[0]][1], learned[have[1]][1], folder, data_root=built,
                                       progress=False)
    except ValueError as error:
        record["not_run"][OCFNET_STAR] = f"{type(error).__name__}: {error}"
        log(f"  OCFNet*: FAILED: {error}")
        return {}
    record["steps"]["ocfnet_star_s"] = combined["seconds"]
    record["ocfnet_star"] = {k: combined[k] for k in ("sequences", "gmo_voxels", "voxels_with_powerbev_flow")}
    return {OCFNET_STAR: {1: folder}}


def demo_tables(results: dict[str, dict[int, Any]], instance_only: set[str]) -> str:
    """The paper's tables: tasks 1-4 and the per-horizon table without the ``instance_only``
    rows (OCFNet*: OCFNet-dagger's occupancy, so the same IoUs), then the VPQ table with them."""
    from cam4docc.viz.tables import horizon_table, task_table, vpq_table

    occupancy = {name: per_task for name, per_task in results.items() if name not in instance_only}
    tasks = sorted({task for per_task in occupancy.values() for task in per_task})
    parts = [task_table(occupancy, task) for task in tasks]
    parts.append(horizon_table(occupancy, tuple(tasks)))
    vpq_tasks = sorted({t for per_task in results.values() for t, r in per_task.items() if "VPQ" in r})
    parts += [vpq_table(results, t) for t in vpq_tasks]
    return "\n\n".join(parts)
