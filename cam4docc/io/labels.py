"""The built dataset ("new format"): reading and writing Cam4DOcc labels.

Layout of a built root (documented in ``docs/format.md``)::

    ROOT/index.json                      dataset facts: grid, version, Np, Nf, source, options
    ROOT/<split>/<sequence_id>.npz       labels of one sequence (sparse, compressed)
    ROOT/<split>/<sequence_id>.json      its metadata: frames, poses, cameras, instances
    ROOT/<split>/frames/<scene>_<k>.npz  nuScenes-Occupancy voxels of key frame k, in its own grid,
                                         shared by every sequence that uses it (``io.fine``)

Labels cover the Nf + 1 output frames t = 0..Nf, all in the present (t = 0) LIDAR_TOP frame:

- ``gmo``  (SparseFrames): inflated GMO voxels (centre inside a valid box) with ``instance``
  (uint16, 1..K, stable over the sequence) and, in a root built with ``build.gmo_classes=eight``,
  ``category`` (uint8, the voxel's GMO category 1..8, ``cam4docc.tasks.GMO_CATEGORIES``).
- ``fine`` (SparseFrames, absent without nuScenes-Occupancy; the linked key frames moved into
  the present frame when read): occupied voxels with ``cls`` (uint8, OpenOccupancy ids 1..16;
  ``IGNORE`` = noise, or a movable-class voxel that belongs to no valid instance) and
  ``instance`` (uint16, the valid instance of a movable-class voxel, else 0).
- ``centres`` float32 (Np + Nf + 1) x (K + 1) x 3: instance centres (metres) at t = -Np..Nf,
  NaN where the instance is absent; row 0 is unused.

3D backward centripetal flow is not stored per voxel: it is exactly
``centre of the instance at t-1 - voxel centre`` (the instance's own centre at its first
frame), computed by ``read_flow`` from ``centres``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from cam4docc.errors import damaged_file_errors
from cam4docc.geometry import VoxelGrid
from cam4docc.io.atomic import atomic_path, atomic_write_json, atomic_write_text, write_npz_deterministic  # noqa: F401
from cam4docc.io.fine import (  # noqa: F401 (re-exported)
    FRAMES_DIR,
    MOVABLE,
    OCC_MOVABLE,
    OCC_NOISE,
    OCC_STATIC,
    STATIC,
    FineFormatError,
    FineFrame,
    FineLinks,
    frame_path,
    read_frame,
    write_frame,
)
from cam4docc.io.npz import read_npz
from cam4docc.io.paths import safe_name
from cam4docc.io.sparse import MemberLimit, SparseFrames, UnorderedFrames
from cam4docc.tasks import (  # noqa: F401 (the class ids, re-exported)
    CLASS_NAMES,
    EIGHT_GSO,
    FREE,
    GMO,
    GMO_CATEGORIES,
    GSO,
    IGNORE,
    category_id,
    check_gmo_classes,
    get_task,
    gmo_classes_of,
)

FORMAT_NAME = "cam4docc-labels"
#: 2: fine labels in shared key-frame files, moved into the present frame by inverse mapping;
#: 3: flat-index gaps as varints (``gaps``, io.sparse), members stored where deflate barely pays.
FORMAT_VERSION = 3
#: The versions this code reads (a version-2 root's ``delta`` gaps are read as well).
READABLE_FORMAT_VERSIONS = (2, 3)

#: OpenOccupancy movable class id -> its GMO category (eight-class labels, ``build.gmo_classes=eight``).
OCC_CATEGORIES = {2: "bicycle", 3: "bus", 4: "car", 5: "construction_vehicle", 6: "motorcycle", 7: "pedestrian",
                  9: "trailer", 10: "truck"}
_CATEGORY_OF_CLASS = np.zeros(256, np.uint8)
_CATEGORY_OF_CLASS[list(OCC_CATEGORIES)] = [category_id(name) for name in OCC_CATEGORIES.values()]
#: OpenOccupancy class id -> task label of a fine voxel, per ``gmo_classes``: GSO, GMO (movable; with
#: ``eight`` its category), IGNORE (noise).
_LABEL_OF_CLASS = {"one": np.where(STATIC, GSO, np.where(MOVABLE, GMO, IGNORE)).astype(np.uint8),
                   "eight": np.where(STATIC, EIGHT_GSO, np.where(MOVABLE, _CATEGORY_OF_CLASS, IGNORE)).astype(np.uint8)}
#: The same for each fine task that lists only fine voxels (task 2: GSO is "other", FREE), by (task, gmo_classes).
_TASK_LABEL_OF_CLASS = {(task, mode): np.where(STATIC, FREE, table).astype(np.uint8) if task == 2 else table
                        for mode, table in _LABEL_OF_CLASS.items() for task in (2, 4)}
#: The tasks ``read_fine_task_labels`` reads (task 3 lays the inflated GMO boxes over them).
UNORDERED_TASKS = (2, 4)


class LabelFormatError(ValueError):
    """A built root or sequence file is missing or malformed; the message names the file."""


# --------------------------------------------------------------------------- metadata schema
@dataclasses.dataclass
class CameraMeta:
    """One camera image of one input frame. Paths are relative to the dataset root."""

    channel: str
    path: str
    width: int
    height: int
    intrinsic: list[list[float]]  # 3 x 3, pixels
    lidar_from_camera: list[list[float]]  # 4 x 4: this frame's LIDAR_TOP <- camera (metres)


@dataclasses.dataclass
class FrameMeta:
    """One key frame of the sequence, t = -Np..Nf."""

    t: int
    sample_token: str
    timestamp: int  # microseconds
    lidar_token: str
    lidar_path: str
    global_from_lidar: list[list[float]]  # 4 x 4
    present_from_lidar: list[list[float]]  # 4 x 4: present LIDAR_TOP <- this frame's LIDAR_TOP
    cameras: list[CameraMeta]
    #: 4 x 4: this frame's ego (its LIDAR_TOP timestamp) <- LIDAR_TOP, the LiDAR calibration (metres);
    #: None in roots built before it was stored (readers fall back to a configured calibration).
    ego_from_lidar: list[list[float]] | None = None


@dataclasses.dataclass
class InstanceMeta:
    """One valid instance; ``id`` is its label id in this sequence."""

    id: int
    instance_token: str
    category: str  # the dataset's own category name, e.g. "vehicle.car"
    gmo_class: str  # one of the eight GMO classes, e.g. "car"
    first_t: int
    last_t: int
    #: Optional: its boxes in the present frame, one per frame t where it exists, as
    #: {"t": int, "centre": [x, y, z] m, "size": [w, l, h] m, "rotation": [w, x, y, z] box -> present},
    #: and ``"interpolated": true`` on a box filled into a gap of the track (no annotation there)
    #: (used by the constant-velocity reference forecaster and the BEV labels, ``io.bev``; empty
    #: if the builder stored none).
    boxes: list[dict[str, Any]] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class SequenceMeta:
    sequence_id: str
    split: str
    scene_token: str
    scene_name: str
    frames: list[FrameMeta]
    instances: list[InstanceMeta]

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "SequenceMeta":
        frames = [
            FrameMeta(**{**f, "cameras": [CameraMeta(**c) for c in f["cameras"]]}) for f in data["frames"]
        ]
        instances = [InstanceMeta(**i) for i in data["instances"]]
        return cls(**{**data, "frames": frames, "instances": instances})


# --------------------------------------------------------------------------- the root
@dataclasses.dataclass
class DatasetIndex:
    """``index.json``: what every sequence of a built root shares."""

    grid: VoxelGrid
    num_past: int
    num_future: int
    source: str  # "nuscenes" | "lyft"
    version: str  # dataset version, e.g. "v1.0-trainval"
    dataroot: str  # where the camera images and point clouds are
    has_fine: bool  # fine-grained labels present (nuScenes-Occupancy was given)
    frame_interval: float  # seconds between key frames (0.5 nuScenes, 0.2 Lyft)
    options: dict[str, Any] = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["grid"] = {
            "lower": list(self.grid.lower),
            "upper": list(self.grid.upper),
            "voxel_size": self.grid.voxel_size,
        }
        return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **data}


def write_index(root: str | os.PathLike, index: DatasetIndex) -> None:
    atomic_write_json(Path(root) / "index.json", index.to_json())


def read_index(root: str | os.PathLike) -> DatasetIndex:
    path = Path(root) / "index.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise LabelFormatError(f"{path}: not found; is {root} a built Cam4DOcc root (cam4docc build)?") from None
    except json.JSONDecodeError as error:
        raise LabelFormatError(f"{path}: broken JSON: {error}") from error
    if not isinstance(data, dict):
        raise LabelFormatError(f"{path}: expected a JSON object, got {type(data).__name__}")
    if data.get("format") != FORMAT_NAME:
        raise LabelFormatError(f"{path}: not a {FORMAT_NAME} index (format={data.get('format')!r})")
    if data.get("format_version") not in READABLE_FORMAT_VERSIONS:
        raise LabelFormatError(f"{path}: built with format_version {data.get('format_version')}, this cam4docc reads "
                               f"{' and '.join(map(str, READABLE_FORMAT_VERSIONS))}: rebuild the root with cam4docc "
                               "build into a new --out")
    fields = {f.name for f in dataclasses.fields(DatasetIndex)}
    try:
        grid = VoxelGrid(tuple(data["grid"]["lower"]), tuple(data["grid"]["upper"]), data["grid"]["voxel_size"])
        return DatasetIndex(**{**{k: v for k, v in data.items() if k in fields}, "grid": grid})
    except (KeyError, TypeError, ValueError) as error:
        raise LabelFormatError(f"{path}: malformed index ({type(error).__name__}: {error})") from error


def list_sequences(root: str | os.PathLike, split: str | None = None) -> list[str]:
    """Sorted sequence ids of a built root, of one split (``train``, ``val``) or all."""
    root = Path(root)
    read_index(root)
    splits = [safe_name(split, "split")] if split else sorted(p.name for p in root.iterdir() if p.is_dir())
    return sorted(p.stem for s in splits for p in (root / s).glob("*.npz"))


def sequence_path(root: str | os.PathLike, sequence_id: str, suffix: str = ".npz") -> Path:
    """Path of a sequence's file (any split); LabelFormatError if there is none."""
    root = Path(root)
    name = safe_name(f"{sequence_id}{suffix}", f"sequence {sequence_id!r}")
    # no glob: a sequence id is a name, never a pattern
    matches = sorted(path for path in (split / name for split in root.iterdir() if split.is_dir()) if path.is_file())
    if not matches:
        raise LabelFormatError(f"sequence {sequence_id!r}: no {sequence_id}{suffix} under {root}")
    return matches[0]


def sequence_exists(root: str | os.PathLike, split: str, sequence_id: str) -> bool:
    """True when both files of a finished sequence are on disk (used to resume builds)."""
    base = Path(root) / safe_name(split, "split") / safe_name(sequence_id, "sequence id")
    return base.with_suffix(".npz").is_file() and base.with_suffix(".json").is_file()


# --------------------------------------------------------------------------- writing
def write_sequence(
    root: str | os.PathLike,
    meta: SequenceMeta,
    gmo: SparseFrames,
    centres: np.ndarray,
    fine: FineLinks | SparseFrames | None = None,
) -> None:
    """Write one sequence's labels and metadata atomically (npz first, then json: a sequence
    counts as finished only when its json exists). ``fine``: links to key frames already written
    (``io.fine.write_frame``), or present-frame SparseFrames (payloads ``cls``, ``instance``),
    stored as key frames of their own with identity transforms."""
    base = Path(root) / safe_name(meta.split, f"scene {meta.scene_name!r}: split") / safe_name(
        meta.sequence_id, f"scene {meta.scene_token}: sequence id")
    arrays = {"centres": np.asarray(centres, dtype=np.float32), **gmo.encode("gmo")}
    if isinstance(fine, SparseFrames):
        fine = _own_frames(root, meta, fine)
    if fine is not None:
        arrays.update(fine.encode())
    with atomic_path(base.with_suffix(".npz")) as tmp:
        write_npz_deterministic(tmp, arrays)
    # compact JSON: only then does json use its C encoder (indent forces the pure-Python one)
    atomic_write_text(base.with_suffix(".json"), json.dumps(_plain(meta), separators=(",", ":")) + "\n")


def _own_frames(root: str | os.PathLike, meta: SequenceMeta, fine: SparseFrames) -> FineLinks:
    """Present-frame fine labels written as the sequence's own key frames ``<id>_t<t>``."""
    grid = read_index(root).grid
    names, instances = [], []
    for t in range(fine.num_frames):
        index, values = fine.frame(t)
        names.append(f"{meta.sequence_id}_t{t}")
        write_frame(frame_path(root, meta.split, names[-1]), FineFrame(grid, index, values["cls"]))
        instances.append(values["instance"][MOVABLE[values["cls"]]].astype(np.uint16))
    return FineLinks(names, np.tile(np.eye(4), (fine.num_frames, 1, 1)), instances)


def _plain(value: Any) -> Any:
    """``dataclasses.asdict`` without its deep copy of every list of numbers."""
    if dataclasses.is_dataclass(value):
        return {field.name: _plain(getattr(value, field.name)) for field in dataclasses.fields(value)}
    if isinstance(value, list) and value and dataclasses.is_dataclass(value[0]):
        return [_plain(item) for item in value]
    return value


# --------------------------------------------------------------------------- reading
def read_meta(root: str | os.PathLike, sequence_id: str) -> SequenceMeta:
    path = sequence_path(root, sequence_id, ".json")
    try:
        return SequenceMeta.from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError, KeyError, AttributeError) as error:
        raise LabelFormatError(f"{path}: malformed sequence metadata: {error}") from error


def _load_arrays(path: Path, prefixes: tuple[str, ...], index: DatasetIndex) -> dict[str, np.ndarray]:
    """The npz members of ``path`` whose names start with one of ``prefixes``, each bounded by
    the grid and frames of ``index`` before it is inflated (``_SequenceLimit``)."""
    try:
        return read_npz(path, lambda name: name.startswith(prefixes), limit=_SequenceLimit(index),
                        first=("gmo/offsets",))
    except damaged_file_errors() as error:
        raise LabelFormatError(f"{path}: cannot read labels: {type(error).__name__}: {error}") from error


class _SequenceLimit:
    """``io.npz.Limit`` of one sequence file's members (``_load_arrays``): the GMO voxels by their
    offsets (``io.sparse.MemberLimit``), the rest by the frames and grid of the root's ``index``
    (instance ids are uint16: at most 65535 instances; a key frame's grid holds at most 8 times
    the root's voxels, source voxels being no larger than the root's)."""

    def __init__(self, index: DatasetIndex):
        frames, voxels = index.num_future + 1, index.grid.num_voxels
        self.gmo = MemberLimit("gmo", index.grid.shape)
        self.fixed = {
            "centres": (12 * (index.num_past + frames) << 16, "the float32 centres of 65535 instances"),
            "fine/frames": (4 * 1024 * frames, f"{frames} key-frame names"),
            "fine/present_from_frame": (128 * frames, f"{frames} float64 4 x 4 transforms"),
            "fine/instance_offsets": (8 * (frames + 1), f"the offsets of {frames} frames"),
            "fine/instance": (2 * 8 * voxels * frames, f"the uint16 instance ids of {frames} key frames")}

    def __call__(self, name: str, arrays: dict[str, np.ndarray]) -> tuple[int, str]:
        if name in self.fixed:
            return self.fixed[name]
        return self.gmo(name, arrays) or (0, "nothing (not a labels member)")


def _decode(path: Path, arrays: dict[str, np.ndarray], prefix: str, shape: tuple[int, int, int]) -> SparseFrames:
    try:
        return SparseFrames.decode(arrays, prefix, shape)
    except (KeyError, ValueError) as error:
        raise LabelFormatError(f"{path}: malformed labels: {error}") from error


def _select_voxels(frames: SparseFrames, keep: np.ndarray, values: dict[str, np.ndarray]) -> SparseFrames:
    """The voxels of ``frames`` where ``keep`` (bool M), with ``values`` (name -> M) kept there."""
    kept = np.cumsum(np.concatenate([[0], keep]), dtype=np.int64)[frames.offsets]  # kept voxels before each offset
    return SparseFrames(frames.shape, kept, frames.index[keep], {name: value[keep] for name, value in values.items()})


class SequenceLabels:
    """All stored labels of one sequence; derive any task from it. The fine-grained labels are
    read and decoded only when a task needs them (tasks 1 and 3-with-boxes-only never pay)."""

    def __init__(self, root: str | os.PathLike, sequence_id: str, index: DatasetIndex | None = None):
        self.index = index or read_index(root)
        self.sequence_id = sequence_id
        self.path = sequence_path(root, sequence_id)
        arrays = _load_arrays(self.path, ("gmo/", "centres"), self.index)
        self.gmo = _decode(self.path, arrays, "gmo", self.index.grid.shape)
        if "centres" not in arrays:
            raise LabelFormatError(f"{self.path}: malformed labels: no 'centres' array")
        self.centres = arrays["centres"]
        frames = self.index.num_past + self.index.num_future + 1
        if self.centres.dtype.kind != "f" or self.centres.ndim != 3 or self.centres.shape[::2] != (frames, 3):
            raise LabelFormatError(f"{self.path}: malformed labels: centres {self.centres.dtype} {self.centres.shape}, "
                                   f"not float32 ({frames}, instances + 1, 3)")

    @functools.cached_property
    def fine(self) -> SparseFrames | None:
        """Fine-grained labels in the present frame (payloads ``cls``, ``instance``), or None
        when not built: each linked key frame moved by ``io.fine.resample_to_present``."""
        frames = _fine_frames(self.path, self.sequence_id, self.index, lambda links, t, source: links.present_frame(
            t, self.index.grid, source))
        return None if frames is None else SparseFrames.concatenate(self.index.grid.shape, frames)

    def _require_eight(self) -> np.ndarray:
        """The inflated GMO voxels' categories (uint8 M, 1..8); LabelFormatError naming the file when
        the root was not built with ``build.gmo_classes=eight`` or its categories are malformed."""
        _require_eight_root(self.index, self.sequence_id)
        category = self.gmo.values.get("category")
        if category is None or category.dtype != np.uint8 or (len(category) and not (
                1 <= category.min() and category.max() <= len(GMO_CATEGORIES))):
            raise LabelFormatError(f"{self.path}: malformed labels: gmo/category must be uint8 "
                                   f"1..{len(GMO_CATEGORIES)} in a root built with build.gmo_classes=eight")
        return category

    def _require_fine(self, task: int) -> SparseFrames:
        if self.fine is None:
            raise LabelFormatError(
                f"sequence {self.sequence_id!r}: task {task} needs fine-grained labels, but this root was "
                "built without nuScenes-Occupancy (--occ-root)"
            )
        return self.fine

    def sparse_labels(self, task: int, gmo_classes: str = "one") -> SparseFrames:
        """The task's labels as SparseFrames with payload ``label`` (uint8: GMO, GSO or IGNORE;
        with ``gmo_classes="eight"``, a root built so only, each GMO voxel's category 1..8 and GSO
        9: ``cam4docc.tasks.LABEL_CLASSES``); voxels not listed are FREE/other."""
        gso = get_task(task, gmo_classes).gso
        gmo_label = self._require_eight() if gmo_classes == "eight" else np.full(len(self.gmo.index), GMO, np.uint8)
        if task == 1:
            return SparseFrames(self.gmo.shape, self.gmo.offsets, self.gmo.index, {"label": gmo_label})
        fine = self._require_fine(task)
        # a movable class without an instance is IGNORE already
        fine_label = _LABEL_OF_CLASS[gmo_classes][fine.values["cls"]]
        if task == 4:
            return SparseFrames(fine.shape, fine.offsets, fine.index, {"label": fine_label})
        if task == 2:
            return _select_voxels(fine, fine_label != gso, {"label": fine_label})
        frames = []  # task 3: inflated GMO over fine GSO; fine GMO outside the boxes is ambiguous
        for t in range(self.gmo.num_frames):
            gmo_index, _ = self.gmo.frame(t)
            gmo_lo, gmo_hi = self.gmo.offsets[t], self.gmo.offsets[t + 1]
            lo, hi = fine.offsets[t], fine.offsets[t + 1]
            fine_index, label = fine.index[lo:hi], fine_label[lo:hi]  # (fine_label is this call's own)
            label[label != gso] = IGNORE  # (fine labels are GSO, GMO or IGNORE)
            outside = ~np.isin(fine_index, gmo_index, assume_unique=True)
            # both sorted and disjoint: one sort of (index, label) keys merges them
            key = np.sort(np.concatenate([gmo_index << 8 | gmo_label[gmo_lo:gmo_hi],
                                          fine_index[outside] << 8 | label[outside]]))
            frames.append((key >> 8, {"label": (key & 255).astype(np.uint8)}))
        return SparseFrames.concatenate(self.gmo.shape, frames)

    def sparse_instances(self, task: int) -> SparseFrames:
        """GMO voxels of the task with payload ``instance`` (uint16 ids)."""
        if task in (1, 3):
            return self.gmo
        fine = self._require_fine(task)
        return _select_voxels(fine, fine.values["instance"] > 0, {"instance": fine.values["instance"]})

    def flow(self, task: int = 1) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per output frame t = 0..Nf: (flat indices M of GMO voxels, flow M x 3 in metres),
        the 3D backward centripetal flow: from the voxel centre to its instance's centre at
        t - 1, or to its own centre at the instance's first frame."""
        instances = self.sparse_instances(task)
        num_past = self.index.num_past
        result = []
        for t in range(instances.num_frames):
            index, values = instances.frame(t)
            ids = values["instance"].astype(np.int64)
            row = num_past + t - 1  # with Np = 0 there is no t = -1: the flow at t = 0 is to its own centre
            previous = self.centres[row, ids] if row >= 0 else np.full((len(ids), 3), np.nan, np.float32)
            current = self.centres[num_past + t, ids]
            target = np.where(np.isfinite(previous), previous, current)
            flow = target - self.index.grid.flat_to_centre(index)
            result.append((index, flow.astype(np.float32)))
        return result


def _fine_links(path: Path, index: DatasetIndex) -> FineLinks | None:
    """The fine-label links of the sequence file ``path`` (of the root of ``index``), None when it has none."""
    arrays = _load_arrays(path, ("fine/",), index)
    if "fine/frames" not in arrays:
        return None
    try:
        return FineLinks.decode(arrays)
    except (KeyError, ValueError) as error:
        raise LabelFormatError(f"{path}: malformed fine-label links: {error}") from error


def _fine_frames(path: Path, sequence_id: str, index: DatasetIndex, present) -> list | None:
    """``present(links, t, key frame)`` of each frame t of the sequence file ``path``'s fine
    labels (of the root of ``index``), None when it has none; LabelFormatError naming the file or the sequence."""
    links = _fine_links(path, index)
    if links is None:
        return None
    frames = []
    for t, name in enumerate(links.frames):
        try:
            frames.append(present(links, t, read_frame(frame_path(path.parent.parent, path.parent.name, name))))
        except (FineFormatError, ValueError) as error:
            raise LabelFormatError(f"sequence {sequence_id!r}: {error}") from error
    return frames


def _require_eight_root(index: DatasetIndex, sequence_id: str) -> None:
    """LabelFormatError unless the root of ``index`` was built with ``build.gmo_classes=eight``."""
    if gmo_classes_of(index.options) != "eight":
        raise LabelFormatError(f"sequence {sequence_id!r}: eight-class GMO labels need a root built with "
                               "build.gmo_classes=eight; this one was built with build.gmo_classes=one")


def read_fine_task_labels(root: str | os.PathLike, sequence_id: str, task: int,
                          index: DatasetIndex | None = None, gmo_classes: str = "one") -> UnorderedFrames:
    """What scoring needs of a fine task's labels (task 2 or 4, ``UNORDERED_TASKS``): the
    voxels and payload ``label`` of ``SequenceLabels(...).sparse_labels(task)``, each frame's
    voxels in no particular order (int32 flat indices), read without the GMO boxes, instance
    ids or sort (``io.fine.FineLinks.present_labels``), the frames moved straight into one pair
    of arrays (room for 8 moved voxels per key-frame voxel, of which only the pages written are
    ever mapped). ``index``: the root's, when read already; ``gmo_classes``: as ``sparse_labels``."""
    if task not in UNORDERED_TASKS:
        raise ValueError(f"read_fine_task_labels: task {task} is not one of {UNORDERED_TASKS}")
    label_of_class = _TASK_LABEL_OF_CLASS[(task, check_gmo_classes(gmo_classes))]
    index = index or read_index(root)
    if gmo_classes == "eight":
        _require_eight_root(index, sequence_id)
    grid = index.grid
    path = sequence_path(root, sequence_id)
    links = _fine_links(path, index)
    if links is None:
        raise LabelFormatError(f"sequence {sequence_id!r}: task {task} needs fine-grained labels, but this root was "
                               "built without nuScenes-Occupancy (--occ-root)")
    try:
        sources = [read_frame(frame_path(path.parent.parent, path.parent.name, name)) for name in links.frames]
        room = 8 * sum(len(source.flat) for source in sources)
        present, label = np.empty(room, np.int32), np.empty(room, np.uint8)
        offsets = [0]
        for t, source in enumerate(sources):
            moved, _ = links.present_labels(t, grid, source, label_of_class,
                                            (present[offsets[-1]:], label[offsets[-1]:]))
            offsets.append(offsets[-1] + len(moved))
    except (FineFormatError, ValueError) as error:
        raise LabelFormatError(f"sequence {sequence_id!r}: {error}") from error
    total = offsets[-1]
    return UnorderedFrames(grid.shape, np.asarray(offsets, np.int64), present[:total], {"label": label[:total]})


def read_labels(root: str | os.PathLike, sequence_id: str, task: int, gmo_classes: str = "one") -> np.ndarray:
    """Labels of ``task`` (1-4): uint8 (Nf + 1) x X x Y x Z, 0 free/other, 1 GMO, 2 GSO, 255 ignore;
    with ``gmo_classes="eight"`` (a root built so) 1..8 the GMO categories and 9 GSO."""
    return SequenceLabels(root, sequence_id).sparse_labels(task, gmo_classes).to_dense("label", np.uint8, FREE)


def read_instances(root: str | os.PathLike, sequence_id: str, task: int = 1) -> np.ndarray:
    """Instance ids of the task's GMO voxels: int32 (Nf + 1) x X x Y x Z, 0 = none."""
    return SequenceLabels(root, sequence_id).sparse_instances(task).to_dense("instance", np.int32, 0)


def read_flow(root: str | os.PathLike, sequence_id: str, task: int = 1) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per frame t = 0..Nf: (GMO voxel indices M x 3 (int64), flow M x 3 in metres)."""
    labels = SequenceLabels(root, sequence_id)
    return [(labels.index.grid.unflatten(flat), flow) for flat, flow in labels.flow(task)]
