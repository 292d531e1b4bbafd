"""``BuildConfig``: every choice the dataset builder makes, as named options.

The defaults follow the paper where it is explicit and say what they chose where it is not
(``docs/format.md`` lists each option beside the reference implementation's behaviour).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from cam4docc.config import GridConfig, SequenceConfig
from cam4docc.geometry import VoxelGrid
from cam4docc.tasks import check_gmo_classes


@dataclasses.dataclass
class BuildConfig:
    """Options of ``cam4docc build``; saved as ``OUT/build_config.yaml`` beside the labels.

    - ``preset``: ``paper`` (the options below) or ``reference``: task-1 voxels, instance ids
      and flow centres exactly as the reference implementation makes them
      (``cam4docc.builder.reference_mode``); the task-1 options below then keep their
      defaults, and the grid's shape must be a multiple of 4 (its 0.8 m flow blocks).
    - ``grid``: the label grid in the present LIDAR_TOP frame (metres).
    - ``sequence``: Np past and Nf future key frames around the present one.
    - ``box_mode``: inflated GMO voxels are those whose centres lie inside the ``oriented`` box,
      or every voxel of the axis-aligned ``hull`` of its 8 corners (the reference's choice).
    - ``range_rule``: an instance whose box centre leaves the grid in an output frame
      (t = 0..Nf) is dropped as a whole (``instance``, the paper's rule 3) or only in the
      frames where it is outside (``frame``, the reference's behaviour).
    - ``min_visibility``: nuScenes visibility level (1: 0-40 %, 2: 40-60 %, ...). An instance
      is dropped unless one of its annotations at t <= 0 reaches this level (rule 1: a
      newcomer seen under 40 % only). Annotations of unknown visibility always pass.
    - ``flow_centre``: the instance centre that backward centripetal flow points to: the
      ``box`` centre, or ``voxel_mean``, the mean centre of its inflated voxels (the
      reference's choice, there in coarse voxel units).
    - ``fine_instance_margin``: metres added on every side of a valid box when assigning
      movable-class nuScenes-Occupancy voxels to it (LiDAR-derived voxels stick out slightly).
    - ``include_emergency``: count emergency vehicles (nuScenes ``vehicle.emergency.*``, Lyft
      ``emergency_vehicle``) as GMO (police -> car, ambulance -> truck), as the reference did.
    - ``occupancy_grid``: the grid of the nuScenes-Occupancy files, in each frame's LiDAR frame.
    - ``gmo_classes``: GMO labelled as ``one`` class (the reference's V1.1) or as its ``eight``
      categories (V1.2: each inflated GMO voxel stores its instance's category,
      ``cam4docc.tasks.GMO_CATEGORIES``; fine-grained GMO takes its nuScenes-Occupancy class).
      With ``preset=reference``, the reference's V1.2 rules choose the instances and their
      categories (``reference_mode.REFERENCE_V12_CLASSES``).
    """

    preset: Literal["paper", "reference"] = "paper"
    grid: GridConfig = dataclasses.field(default_factory=GridConfig)
    sequence: SequenceConfig = dataclasses.field(default_factory=SequenceConfig)
    box_mode: Literal["oriented", "hull"] = "oriented"
    range_rule: Literal["instance", "frame"] = "instance"
    min_visibility: int = 2
    flow_centre: Literal["box", "voxel_mean"] = "box"
    fine_instance_margin: float = 0.2
    include_emergency: bool = True
    occupancy_grid: GridConfig = dataclasses.field(default_factory=GridConfig)
    gmo_classes: Literal["one", "eight"] = "one"

    def __post_init__(self) -> None:
        if self.sequence.num_past < 0 or self.sequence.num_future < 0:
            raise ValueError(f"sequence: num_past and num_future must be >= 0, got {self.sequence}")
        if not 1 <= self.min_visibility <= 4:
            raise ValueError(f"min_visibility must be a nuScenes visibility level 1..4, got {self.min_visibility}")
        check_gmo_classes(self.gmo_classes)
        if self.fine_instance_margin < 0:
            raise ValueError(f"fine_instance_margin must be >= 0 metres, got {self.fine_instance_margin}")
        if self.preset == "reference":
            self._check_reference_preset()

    def _check_reference_preset(self) -> None:
        """``preset=reference`` replaces the task-1 rules: an option of them set as well is a mistake."""
        defaults = BuildConfig()
        changed = [name for name in ("box_mode", "range_rule", "min_visibility", "flow_centre", "include_emergency")
                   if getattr(self, name) != getattr(defaults, name)]
        if changed:
            raise ValueError(f"build.preset=reference follows the reference's own rules; drop build.{changed[0]} "
                             f"(it applies to build.preset=paper only)")
        shape = VoxelGrid.from_config(self.grid).shape
        if any(n % 4 for n in shape):
            raise ValueError(f"build.preset=reference: the grid's shape {shape} must be a multiple of 4 "
                             "(the reference's flow uses 4 x 4 x 4-voxel blocks)")

    def label_options(self) -> dict:
        """The options that change label content, for ``index.json``. ``gmo_classes`` is recorded
        only when it is ``eight``: a one-class root's index is the same as before the option, so
        older roots resume and read as ``one`` (``cam4docc.tasks.gmo_classes_of``)."""
        options = {
            "preset": self.preset,
            "box_mode": self.box_mode,
            "range_rule": self.range_rule,
            "min_visibility": self.min_visibility,
            "flow_centre": self.flow_centre,
            "fine_instance_margin": self.fine_instance_margin,
            "include_emergency": self.include_emergency,
        }
        if self.gmo_classes != "one":
            options["gmo_classes"] = self.gmo_classes
        return options
