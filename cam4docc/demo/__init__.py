"""``cam4docc demo``: the whole benchmark, end to end, on a synthetic world.

Synthesises a ``mini`` world (nuScenes format), builds the labels of all four tasks, writes
the reference forecasts (static-oracle, constant-velocity), trains the learned methods
(``methods.BUILTIN_METHODS``: OCFNet-dagger on all training sequences, the static world,
PowerBEV-3D on the GMO tasks; OCFNet on a uniform 1/6 and SPC with ``--methods``) for the same
number of optimiser steps, as many as the time budget allows (``budget``), forecasts the val
split, forms OCFNet* from the OCFNet-dagger and PowerBEV-3D forecasts, evaluates everything,
prints the paper's tables and writes ``DIR/report.md`` (``report``), ``DIR/report.html`` (the
same with the 4D viewer of the figured sequences), ``DIR/demo.json`` (the ``record.DemoRecord``),
``DIR/demo_config.yaml`` and figures of a few sequences.

To fit the budget, one model is trained per kind of GMO label by default: the task-3 model
(inflated GMO + GSO) is also scored on task 1, the task-4 model on task 2 (their GMO output is
exactly a task-1 / task-2 forecast; GSO counts as "rest"). ``--train-per-task`` trains one
model per task, as the paper does.

Modules: ``config`` (DemoConfig), ``methods`` (the rows, the run plan), ``budget`` (equal
steps, the clock), ``training``, ``pipeline`` (``run_demo``: the steps in order), ``record``,
``report``, ``cli``.
"""

from cam4docc.demo.config import DemoConfig
from cam4docc.demo.pipeline import run_demo
from cam4docc.demo.record import DemoRecord, RunRecord

__all__ = ["DemoConfig", "DemoRecord", "RunRecord", "run_demo"]
