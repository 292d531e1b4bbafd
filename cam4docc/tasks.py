"""The four Cam4DOcc tasks (paper Sec. 3.2) and the class ids of built labels: one table.

Every other module derives from ``TASKS`` what it needs: the classes a task scores, its title,
whether it is GMO-only (tasks 1, 2: GMO vs rest) and how many classes a model predicts
(free/other + the scored classes).
"""

from __future__ import annotations

import dataclasses

# Class ids of built labels (docs/format.md).
FREE, GMO, GSO, IGNORE = 0, 1, 2, 255
CLASS_NAMES = {GMO: "GMO", GSO: "GSO"}


@dataclasses.dataclass(frozen=True)
class Task:
    """One evaluation task. ``classes``: the class ids it scores (GMO, then GSO);
    ``fine``: its labels need nuScenes-Occupancy voxels (the boxes alone give only task 1)."""

    id: int
    title: str
    classes: tuple[int, ...]
    fine: bool

    @property
    def num_classes(self) -> int:
        """Classes a model predicts for this task: free/other + the scored ones."""
        return len(self.classes) + 1

    @property
    def gmo_only(self) -> bool:
        """Tasks 1 and 2 score GMO against everything else."""
        return self.classes == (GMO,)

    @property
    def heading(self) -> str:
        return f"Task {self.id}: {self.title}"


TASKS: dict[int, Task] = {
    1: Task(1, "inflated GMO", (GMO,), fine=False),
    2: Task(2, "fine-grained GMO", (GMO,), fine=True),
    3: Task(3, "inflated GMO, fine-grained GSO, free space", (GMO, GSO), fine=True),
    4: Task(4, "fine-grained GMO, fine-grained GSO, free space", (GMO, GSO), fine=True),
}
TASK_IDS = tuple(TASKS)
GMO_ONLY_TASKS = tuple(t for t, task in TASKS.items() if task.gmo_only)


def get_task(task: int) -> Task:
    """The table row of ``task``; a ValueError naming the valid ids for anything else."""
    if isinstance(task, bool) or task not in TASKS:
        raise ValueError(f"task must be one of {TASK_IDS}, got {task!r}")
    return TASKS[task]
