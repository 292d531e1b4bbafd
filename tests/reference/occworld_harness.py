"""OccWorld's own forecasting metric (github wzzheng/OccWorld, ``utils/metric_util.py``,
``multi_step_MeanIou``), run on the CPU from its source, read at run time from a bare git mirror
and executed in memory: nothing of it is copied into this repository.

``CAM4DOCC_MIRRORS`` names a folder holding ``wzzheng+OccWorld/repo`` (a bare git mirror; its HEAD).
What runs is their file, with these stand-ins around it (their logic is untouched):
- ``mmengine.MMLogger``: a logger that keeps the lines the metric logs (``'%s : %.2f%%'`` per
  class, ``'mIoU ... at time t: %.2f%%'``), so that the test can compare what it prints;
- ``torch.distributed.all_reduce``: nothing (one process holds every count);
- ``Tensor.cuda()``: the tensor itself, while their methods run (no GPU here).
``occworld_scores`` drives the metric as their ``eval_metric_stp3.py`` does: one instance for the
17 semantic classes and one for ``[1]`` on the occupied (label != 17 -> 1, 17 -> 0) maps, windows
fed one by one, then ``_after_epoch`` and the mean of future indices 1, 3 and 5. A mask is given to
their code as its own ignore label: the ground truth outside the mask is set to ``IGNORE``.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import torch

MIRRORS_VARIABLE = "CAM4DOCC_MIRRORS"
OCCWORLD = "wzzheng+OccWorld"
METRIC_FILE = "utils/metric_util.py"
IGNORE = 255  # the ignore label their metric is given where a mask drops voxels


def mirror() -> Path | None:
    value = os.environ.get(MIRRORS_VARIABLE)
    return Path(value) / OCCWORLD / "repo" if value else None


def missing_mirror() -> str | None:
    """Why the harness cannot run (None when it can)."""
    git_dir = mirror()
    if git_dir is None:
        return f"{MIRRORS_VARIABLE} is not set (a folder holding {OCCWORLD}/repo, a bare git mirror)"
    if not git_dir.is_dir():
        return f"{git_dir}: no mirror of github wzzheng/OccWorld"
    return None


class _Logger:
    """Keeps what their metric logs."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def info(self, message: str, *args) -> None:
        self.lines.append(message % args if args else message)


def load_metric_module() -> types.ModuleType:
    """Their ``utils/metric_util.py`` as a module, with the stand-ins above."""
    source = subprocess.run(["git", f"--git-dir={mirror()}", "show", f"HEAD:{METRIC_FILE}"], capture_output=True,
                            text=True, check=True).stdout
    logger = _Logger()
    mmengine = types.ModuleType("mmengine")
    mmengine.MMLogger = types.SimpleNamespace(get_instance=lambda name: logger, get_current_instance=lambda: logger)
    saved = sys.modules.get("mmengine")
    sys.modules["mmengine"] = mmengine
    try:
        module = types.ModuleType("occworld_metric_util")
        module.__file__ = f"{mirror()}:HEAD:{METRIC_FILE}"
        exec(compile(source, module.__file__, "exec"), module.__dict__)
    finally:
        if saved is None:
            sys.modules.pop("mmengine", None)
        else:
            sys.modules["mmengine"] = saved
    module.dist = types.SimpleNamespace(all_reduce=lambda tensor: None)
    module.captured = logger
    return module


@contextlib.contextmanager
def _cuda_is_cpu():
    original = torch.Tensor.cuda
    torch.Tensor.cuda = lambda self, *args, **kwargs: self
    try:
        yield
    finally:
        torch.Tensor.cuda = original


def occworld_scores(windows, num_future: int = 6) -> dict:
    """``windows``: (ground truth, forecast, mask or None) per window, each ``Nf x X x Y x Z``
    labels 0..17 (17 free). Returns their ``mIoU`` and ``IoU`` per step (percent, as their
    ``_after_epoch`` returns them), their ``avg`` of steps 1, 3, 5 and the ``lines`` they logged."""
    module = load_metric_module()
    names = ["others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
             "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade",
             "vegetation"]
    with _cuda_is_cpu():
        semantic = module.multi_step_MeanIou(list(range(17)), IGNORE, names, "sem", times=num_future)
        occupied = module.multi_step_MeanIou([1], IGNORE, ["occupied"], "vox", times=num_future)
        semantic.reset()
        occupied.reset()
        for gt, pred, mask in windows:
            target = torch.from_numpy(np.asarray(gt, np.int64))[None]
            forecast = torch.from_numpy(np.asarray(pred, np.int64))[None]
            target_occupied = (target != 17).long()
            forecast_occupied = (forecast != 17).long()
            if mask is not None:
                drop = ~torch.from_numpy(np.asarray(mask, bool))[None]
                target = target.masked_fill(drop, IGNORE)
                target_occupied = target_occupied.masked_fill(drop, IGNORE)
            semantic._after_step(forecast, target)
            occupied._after_step(forecast_occupied, target_occupied)
        mious, _ = semantic._after_epoch()
        ious, _ = occupied._after_epoch()
    return {"mIoU": mious, "IoU": ious, "mIoU_avg": (mious[1] + mious[3] + mious[5]) / 3,
            "IoU_avg": (ious[1] + ious[3] + ious[5]) / 3, "lines": module.captured.lines}
