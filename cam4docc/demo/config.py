"""What ``cam4docc demo`` runs (``DemoConfig``) and what it keeps of the time budget for the work
after training. The constants are measured on the demo world (docs/demo.md says how)."""

from __future__ import annotations

import dataclasses

from cam4docc.demo.methods import DEFAULT_METHOD_KEYS
from cam4docc.geometry import VoxelGrid
from cam4docc.tasks import TASK_IDS

#: Folders the demo writes inside DIR (``--overwrite`` removes exactly these).
OUTPUT_DIRS = ("world", "built", "pred", "runs", "results", "figures", "occ3d")
OUTPUT_FILES = ("report.md", "report.html", "demo.json", "demo_config.yaml")
#: Seconds reserved per drawn figure sequence (task 1 with a GIF, task 3).
FIGURE_SECONDS = 12.0
#: Share of the time left that the training plan may fill (the rest absorbs estimation errors).
PLAN_FRACTION = 0.92
#: Seconds reserved per scored forecast and val sequence (reading the files, IoU, VPQ).
EVAL_SECONDS_PER_SEQUENCE = 0.5


@dataclasses.dataclass
class DemoConfig:
    """What the demo runs. ``minutes`` bounds the whole run; training gets what is left."""

    out: str = "demo"
    minutes: float = 15.0
    seed: int = 0
    scenes: int = 4
    frames_per_scene: int = 10
    image_size: tuple[int, int] = (90, 160)
    tasks: tuple[int, ...] = TASK_IDS
    method_keys: tuple[str, ...] = DEFAULT_METHOD_KEYS  # built-in methods (Method.key) to train
    methods: tuple[tuple[str, str], ...] = ()  # (row, preset) to train instead of method_keys
    references: bool = True
    train_per_task: bool = False
    max_steps: int | None = None  # cap optimiser steps per training (smoke tests)
    figures: int = 3
    workers: int = 2
    grid_half_width: float = VoxelGrid.upper[0]  # metres: the label grid is the Cam4DOcc grid cut to |x|, |y| < w
    # torch intra-op threads of this process; 0: measured at the start (demo.threads: 1 or one per core)
    threads: int = 0
    predict_seconds_per_sequence: float = 3.0  # reserved per forecast val sequence
    occ3d: bool = True  # the "Occ3D protocol" section (demo.occ3d)
    occ3d_frames: int = 13  # key frames a scene of its world (a window needs 5 + 6)
    occ3d_train_minutes: float = 1.0  # the most its forecaster trains (demo.occ3d.TRAIN_SHARE of the budget)
