"""The four Cam4DOcc tasks (paper Sec. 3.2) and the class ids of built labels: one table.

Every other module derives from ``TASKS`` what it needs: the classes a task scores, its title,
whether it is GMO-only (tasks 1, 2: GMO vs rest) and how many classes a model predicts
(free/other + the scored classes).

GMO is labelled one of two ways (``build.gmo_classes``, recorded in a built root's
``index.json`` options; ``gmo_classes_of``): ``one`` class, GMO = 1 (the reference's V1.1,
the default), or ``eight``: each GMO voxel carries its category, 1..8 in the paper's order
(``GMO_CATEGORIES``), GSO moves to 9 (the reference's V1.2, ``use_separate_classes=True``).
``LABEL_CLASSES`` names the ids of both; ``get_task(task, gmo_classes)`` the task's row of either.
"""

from __future__ import annotations

import dataclasses

# Class ids of built labels (docs/format.md). FREE and IGNORE are the same in both modes.
FREE, GMO, GSO, IGNORE = 0, 1, 2, 255
CLASS_NAMES = {GMO: "GMO", GSO: "GSO"}

#: ``build.gmo_classes``: GMO as ``one`` class (V1.1) or as its ``eight`` categories (V1.2).
GMO_CLASS_MODES = ("one", "eight")
#: The paper's eight GMO categories, in its order: category ``GMO_CATEGORIES[i]`` has class id
#: i + 1 in eight-class labels (bicycle 1, ..., pedestrian 8).
GMO_CATEGORIES = ("bicycle", "bus", "car", "construction_vehicle", "motorcycle", "trailer", "truck", "pedestrian")
#: GSO's class id in eight-class labels (tasks 3 and 4).
EIGHT_GSO = len(GMO_CATEGORIES) + 1
#: Class id -> name of the scored classes of built labels, per ``build.gmo_classes``.
LABEL_CLASSES: dict[str, dict[int, str]] = {
    "one": dict(CLASS_NAMES),
    "eight": {**{i + 1: name for i, name in enumerate(GMO_CATEGORIES)}, EIGHT_GSO: "GSO"},
}


def category_id(category: str) -> int:
    """The eight-class label id (1..8) of a GMO category name (``"car"`` -> 3); ValueError otherwise."""
    if category not in GMO_CATEGORIES:
        raise ValueError(f"{category!r} is not one of the eight GMO categories {GMO_CATEGORIES}")
    return GMO_CATEGORIES.index(category) + 1


def check_gmo_classes(gmo_classes: str) -> str:
    """``gmo_classes`` itself when it is one of ``GMO_CLASS_MODES``; ValueError naming them otherwise."""
    if gmo_classes not in GMO_CLASS_MODES:
        raise ValueError(f"gmo_classes must be one of {GMO_CLASS_MODES}, got {gmo_classes!r}")
    return gmo_classes


def gmo_classes_of(options: dict) -> str:
    """The ``build.gmo_classes`` a root was built with, from its ``index.json`` ``options``: roots
    built before the option (or with ``one``) do not record it and are ``one``."""
    return check_gmo_classes(options.get("gmo_classes", "one"))


@dataclasses.dataclass(frozen=True)
class Task:
    """One evaluation task. ``classes``: the class ids it scores (GMO, or the eight GMO
    categories, then GSO); ``fine``: its labels need nuScenes-Occupancy voxels (the boxes alone
    give only task 1); ``gmo_classes``: how its labels name GMO (``GMO_CLASS_MODES``)."""

    id: int
    title: str
    classes: tuple[int, ...]
    fine: bool
    gmo_classes: str = "one"

    @property
    def num_classes(self) -> int:
        """Classes a model predicts for this task: free/other + the scored ones (2 / 3, or 9 / 10)."""
        return len(self.classes) + 1

    @property
    def gso(self) -> int:
        """The class id of GSO in this task's labels (2, or 9 with eight GMO classes)."""
        return EIGHT_GSO if self.gmo_classes == "eight" else GSO

    @property
    def gmo_only(self) -> bool:
        """Tasks 1 and 2 score GMO against everything else."""
        return self.gso not in self.classes

    @property
    def gmo_class_ids(self) -> tuple[int, ...]:
        """The scored class ids that are GMO: (1,), or the eight categories (1..8)."""
        return tuple(c for c in self.classes if c != self.gso)

    @property
    def kinds(self) -> tuple[int, ...]:
        """For each class a model predicts (index 0..num_classes-1), its one-class id: FREE, GMO
        for GMO or any of its categories, GSO: ``(0, 1)``, ``(0, 1, ..., 1, 2)``."""
        return (FREE,) + tuple(GMO if c in self.gmo_class_ids else GSO for c in self.classes)

    @property
    def class_names(self) -> tuple[str, ...]:
        """Names of ``classes`` (``LABEL_CLASSES``): ``("GMO", "GSO")``, ``("bicycle", ..., "GSO")``."""
        return tuple(LABEL_CLASSES[self.gmo_classes][c] for c in self.classes)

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
#: The same tasks with the eight GMO categories as classes (``build.gmo_classes=eight``).
EIGHT_CLASS_TASKS: dict[int, Task] = {
    t: dataclasses.replace(task, gmo_classes="eight", classes=tuple(range(1, EIGHT_GSO)) + (
        (EIGHT_GSO,) if GSO in task.classes else ()))
    for t, task in TASKS.items()
}


def class_kinds(num_classes: int) -> tuple[int, ...]:
    """``Task.kinds`` of a model that predicts ``num_classes`` classes (2, 3, 9 or 10): every task
    with that many classes has the same. ValueError for any other count."""
    for task in (*TASKS.values(), *EIGHT_CLASS_TASKS.values()):
        if task.num_classes == num_classes:
            return task.kinds
    raise ValueError(f"no task has {num_classes} classes (2 or 3; 9 or 10 with eight GMO classes)")


def get_task(task: int, gmo_classes: str = "one") -> Task:
    """The table row of ``task`` with GMO as ``gmo_classes`` (``GMO_CLASS_MODES``); a ValueError
    naming the valid ids (or modes) for anything else."""
    if isinstance(task, bool) or task not in TASKS:
        raise ValueError(f"task must be one of {TASK_IDS}, got {task!r}")
    return (EIGHT_CLASS_TASKS if check_gmo_classes(gmo_classes) == "eight" else TASKS)[task]
