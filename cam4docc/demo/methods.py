"""The learned methods of ``cam4docc demo`` (the paper's rows) and which runs train them.

``BUILTIN_METHODS``: OCFNet-dagger (all training sequences), OCFNet (a uniform 1/6 of them),
the static world (OpenOccupancy-C), PowerBEV-3D (GMO tasks only) and SPC (4 training stages).
A new row is one more ``Method`` here.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from cam4docc.errors import UserError
from cam4docc.tasks import TASKS


@dataclasses.dataclass(frozen=True)
class Method:
    """A learned method of the demo: its table row, experiment preset and how it is run.

    ``overrides``: dotted config overrides of every training run. ``gmo_only``: trained and
    scored on the GMO-only tasks only, as the paper does for PowerBEV-3D. ``stages``:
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
    # PowerBEV's own network (CPU size), its BEV instances lifted the reference's way
    Method("powerbev3d", "PowerBEV-3D", "powerbev_tiny", gmo_only=True, vpq=True),
    Method("occprophet", "OccProphet", "occprophet-tiny", vpq=True),
    # repeat: epochs as long as OCFNet-dagger's, so per-epoch work (precise BN, checkpoint) costs the same
    Method("ocfnet", "OCFNet (1/6 data)", "tiny", ("data.subset_fraction=0.1667", "data.repeat=6"), vpq=True),
    # no flow (its flow is zero by definition), so no instances: it is not a row of the VPQ table
    Method("static-world", "OpenOccupancy-C (static world)", "static_world", flow=False),
    Method("spc", "SPC", "spc", flow=False, stages=(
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
              "budget; add it with --methods ... ocfnet",
    "occprophet": "left out of the default methods: a fourth run would cut every method's share of the default "
                  "budget by a quarter; its zoo row is in the tables; add it with --methods ... "
                  "occprophet",
    "spc": "left out of the default methods: it trains in 4 stages, i.e. 4 training runs per model, each "
           "paying the set-up, which a fair share of the default budget cannot pay; add it with --methods ... spc",
}
#: Row order of the tables (the paper's), then OCFNet*, then the reference forecasters.
TABLE_ORDER = ("OpenOccupancy-C (static world)", "SPC", "PowerBEV-3D", "OCFNet (1/6 data)", "OCFNet-dagger",
               "OccProphet")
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


def training_tasks(tasks: tuple[int, ...], has_fine: bool, per_task: bool) -> dict[int, list[int]]:
    """training task -> the tasks its model is scored on. Shared: a 3-class model (task 3 / 4)
    also serves the GMO-only task of the same GMO labels (1 / 2)."""
    tasks = tuple(t for t in tasks if has_fine or not TASKS[t].fine)
    if per_task:
        return {t: [t] for t in tasks}
    plan: dict[int, list[int]] = {}
    for gmo_only, with_gso in ((1, 3), (2, 4)):
        group = [t for t in (gmo_only, with_gso) if t in tasks]
        if group:
            plan[max(group)] = group
    return plan


@dataclasses.dataclass(frozen=True)
class PlannedRun:
    """One training run: ``method`` trained on ``task``, its forecast scored on ``scored``."""

    method: Method
    task: int
    scored: tuple[int, ...]


def planned_runs(plan: dict[int, list[int]], methods: list[Method]) -> list[PlannedRun]:
    """The runs of ``methods`` over the training ``plan`` in priority order: the first label
    kind's runs (tasks 1 / 3) first, methods in order. A GMO-only method trains on the GMO-only
    task of each label kind."""
    runs = []
    for task, scored in plan.items():
        for method in methods:
            if not method.gmo_only:
                runs.append(PlannedRun(method, task, tuple(scored)))
            elif gmo_tasks := [t for t in scored if TASKS[t].gmo_only]:
                runs.append(PlannedRun(method, gmo_tasks[0], (gmo_tasks[0],)))
    return runs
