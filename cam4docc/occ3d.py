"""The Occ3D-nuScenes forecasting protocol (OccWorld's), the second task family beside the four
Cam4DOcc tasks (``cam4docc.tasks``): its grid, classes, windows and reported horizons, one table.

- Grid: 200 x 200 x 16 voxels of 0.4 m over x, y in [-40, 40) m and z in [-1, 5.4) m, in each
  key frame's own ego frame (the ego pose at the LIDAR_TOP timestamp); arrays are (X, Y, Z).
- Labels: 18 ids, 0 ``others`` ... 16 ``vegetation`` (the OpenOccupancy ids of
  ``cam4docc.io.fine``) and 17 ``free``. mIoU is over 0..16; the binary IoU is occupied
  (label != 17) vs free.
- Windows (OccWorld's ``config/occworld.py``: frames 0..4 in, 5..10 out): ``NUM_PAST`` = 5 key
  frames of input, the present (t = 0) the last of them, then ``NUM_FUTURE`` = 6 future key frames
  (2 Hz: 0.5 s .. 3 s). Each future frame is scored in its own ego frame, as OccWorld compares its
  decoded frames with the stored labels of those frames; nothing is moved into the present frame.
- Reported: future steps 2, 4, 6 (0-based indices 1, 3, 5) as 1 s, 2 s, 3 s, and their mean.
"""

from __future__ import annotations

from cam4docc.geometry import VoxelGrid

#: The Occ3D-nuScenes grid (ego frame).
GRID = VoxelGrid((-40.0, -40.0, -1.0), (40.0, 40.0, 5.4), 0.4)
SHAPE = GRID.shape  # (200, 200, 16)
#: The 18 label names, by id (Occ3D-nuScenes / OccWorld's ``labels_16`` with ``free``).
CLASS_NAMES = (
    "others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade",
    "vegetation", "free",
)
NUM_LABELS = len(CLASS_NAMES)  # 18
FREE = 17
#: The classes mIoU averages (every label but free).
SCORED_CLASSES = tuple(range(FREE))
#: The movable classes (their voxels move with their boxes): bicycle, bus, car, construction
#: vehicle, motorcycle, pedestrian, trailer, truck.
MOVABLE_CLASSES = (2, 3, 4, 5, 6, 7, 9, 10)
#: Seconds between key frames (nuScenes, 2 Hz).
FRAME_INTERVAL = 0.5
#: Input key frames (the present is the last) and forecast key frames of OccWorld's protocol.
NUM_PAST, NUM_FUTURE = 5, 6
#: Future-step index (0-based) -> the horizon it reports, in seconds.
REPORTED_STEPS = {1: 1.0, 3: 2.0, 5: 3.0}
#: The members of an Occ3D ``labels.npz`` and their dtype.
LABEL_MEMBERS = ("semantics", "mask_lidar", "mask_camera")


def horizon_key(seconds: float) -> str:
    """1.0 -> ``"1s"`` (the JSON key of a reported horizon)."""
    return f"{seconds:g}s"
