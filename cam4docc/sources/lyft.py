"""Lyft Level 5 source: read a Lyft download through ``lyft_dataset_sdk.LyftDataset`` into the
plain records of ``cam4docc.sources.records`` (the same records the nuScenes adapter yields), so
the builder runs unchanged with ``--source lyft``.

What differs from nuScenes, and what this adapter does about it (``docs/lyft.md``):

- Key frames are 5 Hz (``FRAME_INTERVAL`` = 0.2 s): a 7-frame sequence spans 0.8 s of future.
- Categories are flat names (``car``, ``other_vehicle``, ...), passed on as they are; the
  builder's ``cam4docc.builder.classes.gmo_class`` maps them to GMO (``animal`` is not GMO).
- There is no camera-visibility annotation. ``BoxRecord.visibility`` is filled by a named
  substitute rule (``LyftOptions.visibility``), on the nuScenes scale 1..4 (1 = under 40 %), so
  the builder's "first seen in the past with visibility < 40 %" rule applies as written:
  ``lidar_points`` (default): level 4 when the box holds >= ``min_lidar_points`` lidar points,
  else 1 (the roof lidar is occluded much like the cameras are);
  ``image_fraction``: the fraction of a lattice of points filling the box that projects, in
  front of a camera, into one of the six surround images (no occlusion: with 360 degree camera
  coverage nearly every annotated box counts as visible);
  ``none``: unknown (None), every box counts as visible.
  docs/lyft.md measures how well each rule agrees with rendered visibility on the synthetic world.
- There is no official train/val split. ``split_scenes`` gives the paper's 130 / 50 scenes by a
  seeded permutation of the sorted scene names (or any list of names, or of indices into the
  scene table as FIERY's and PowerBEV's split lists are, from a file).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
from pathlib import Path
from typing import Iterator, Literal, Mapping, Sequence

import numpy as np
import yaml

from cam4docc.geometry import (
    GeometryError,
    box_sample_points,
    invert_transform,
    pose_record_to_transform,
    project_to_image,
    quaternion_to_matrix,
    transform_points,
)
from cam4docc.sources.base import SceneInfo, SourceError, check_unique_tokens, walk_samples
from cam4docc.sources.records import BoxRecord, CameraRecord, KeyFrameRecord, SceneRecord

NAME = "lyft"
#: The official release's name, and the folder of its JSON tables.
DEFAULT_VERSION = "v1.01-train"
#: Seconds between Lyft key frames (5 Hz).
FRAME_INTERVAL = 0.2
#: The six surround cameras (CAM_FRONT_ZOOMED is not used), in nuScenes' usual order.
CAMERAS = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
LIDAR = "LIDAR_TOP"
#: Lyft's nine annotated categories. Which are GMO (all but ``animal``), and as which of the
#: paper's eight classes, is decided by the builder (``cam4docc.builder.classes.gmo_class``).
CATEGORIES = (
    "car", "truck", "bus", "other_vehicle", "emergency_vehicle", "motorcycle", "bicycle", "pedestrian", "animal",
)
#: The paper's split of Lyft's 180 annotated scenes.
PAPER_SPLIT = {"train": 130, "val": 50}
VisibilityRule = Literal["image_fraction", "lidar_points", "none"]
VISIBILITY_RULES = ("image_fraction", "lidar_points", "none")


class LyftSourceError(SourceError):
    """The Lyft download, a table record or an option is not usable; the message names it."""


@dataclasses.dataclass
class LyftOptions:
    """How to read a Lyft download (all named options of ``cam4docc build --source lyft``)."""

    json_dir: str | None = None  # folder of the JSON tables; default <data_path>/<version>
    split_file: str | None = None  # JSON/YAML {split: [scene names or table indices]}; default: seeded 130 / 50
    split_seed: int = 0  # permutation seed of the default split
    visibility: VisibilityRule = "lidar_points"
    visibility_points_per_axis: int = 5  # lattice of 5^3 = 125 points per box for image_fraction
    min_lidar_points: int = 1  # for visibility = lidar_points (the default rule)
    frame_interval: float = FRAME_INTERVAL  # expected key-frame spacing (s), checked per scene
    cameras: tuple[str, ...] = CAMERAS

    def __post_init__(self) -> None:
        if self.visibility not in VISIBILITY_RULES:
            raise LyftSourceError(f"lyft option visibility={self.visibility!r}: expected one of {VISIBILITY_RULES}")
        if self.visibility_points_per_axis < 1 or self.min_lidar_points < 0 or self.frame_interval <= 0:
            raise LyftSourceError(f"lyft options: bad value in {self}")


# --------------------------------------------------------------------------- split
def split_scenes(
    names: Sequence[str], split_file: str | os.PathLike | None = None, seed: int = 0
) -> dict[str, str]:
    """Scene name -> split (``train`` / ``val`` / whatever the file names). ``names``: the
    scene table's names in table order (the order of ``scene.json``).

    Without ``split_file``: the sorted names are permuted with ``numpy.random.default_rng(seed)``
    and the first ``round(n * 130 / 180)`` are ``train``, the rest ``val``: exactly 130 / 50 on
    the full 180-scene release, the same proportion on a subset. With ``split_file`` (JSON or
    YAML ``{split: [scenes]}``): exactly those, each given by its name or by its integer index
    into the scene table in table order (0-based: FIERY's and PowerBEV's ``lyft_splits.py``
    index lists, ``[names[i] for i in TRAIN_LYFT_INDICES]``); a name that is not in the dataset or
    an index out of range is an error, and scenes the file does not list are left out.
    """
    table = list(names)
    names = sorted(names)
    if split_file is None:
        order = np.random.default_rng(seed).permutation(len(names))
        num_train = int(round(len(names) * PAPER_SPLIT["train"] / sum(PAPER_SPLIT.values())))
        return {names[i]: ("train" if rank < num_train else "val") for rank, i in enumerate(order)}
    path = Path(split_file)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise LyftSourceError(f"lyft split file {path}: cannot read: {error}") from error
    if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
        raise LyftSourceError(f"lyft split file {path}: expected a mapping {{split: [scene names or indices]}}")
    known, result = set(names), {}
    for split, members in data.items():
        for member in members:
            name = _scene_of_entry(member, table, path, split)
            if name not in known:
                raise LyftSourceError(f"lyft split file {path}: scene {name!r} ({split}) is not in the dataset")
            if name in result:
                raise LyftSourceError(f"lyft split file {path}: scene {name!r} is in both {result[name]} and {split}")
            result[name] = str(split)
    return result


def _scene_of_entry(member, table: list[str], path: Path, split) -> str:
    """A split file's entry -> the scene name: a name as it is, an int the table's ``member``-th."""
    if isinstance(member, bool) or not isinstance(member, (str, int)):
        raise LyftSourceError(f"lyft split file {path}: {split}: entry {member!r} is neither a scene name nor an "
                              "integer index into the scene table")
    if isinstance(member, str):
        return member
    if not 0 <= member < len(table):
        raise LyftSourceError(f"lyft split file {path}: {split}: scene index {member} is out of range: the scene "
                              f"table has {len(table)} scenes (indices 0..{len(table) - 1}, table order)")
    return table[member]


# --------------------------------------------------------------------------- visibility
def image_fraction(
    boxes: Sequence[Mapping], cameras: Sequence[CameraRecord], points_per_axis: int = 5, min_depth: float = 0.1
) -> np.ndarray:
    """Fraction (N,) in [0, 1] of each box that is seen by at least one camera.

    boxes: N records with ``translation`` (3,) m, ``size`` (w, l, h) m, ``rotation`` (w, x, y, z),
    all in the global frame. Each box is filled with ``points_per_axis**3`` points; a point counts
    when, in some camera, it is at least ``min_depth`` m in front and projects inside the image.
    """
    if not boxes:
        return np.zeros(0)
    points = np.stack(
        [
            box_sample_points(b["translation"], b["size"], quaternion_to_matrix(b["rotation"]), points_per_axis)
            for b in boxes
        ]
    )  # N x P x 3, global
    flat = points.reshape(-1, 3)
    seen = np.zeros(len(flat), dtype=bool)
    for camera in cameras:
        camera_from_global = invert_transform(camera.global_from_ego @ camera.ego_from_camera)
        pixels, depth = project_to_image(transform_points(camera_from_global, flat), camera.intrinsic)
        with np.errstate(invalid="ignore"):
            inside = (
                (depth >= min_depth)
                & (pixels[:, 0] >= 0) & (pixels[:, 0] < camera.width)
                & (pixels[:, 1] >= 0) & (pixels[:, 1] < camera.height)
            )
        seen |= inside
    return seen.reshape(points.shape[:2]).mean(axis=1)


def fraction_to_visibility_level(fraction: np.ndarray) -> np.ndarray:
    """Visible fraction(s) in [0, 1] -> nuScenes visibility levels 1..4 (0-40 %, 40-60 %,
    60-80 %, 80-100 %), int64 of the same shape."""
    return 1 + np.searchsorted(np.array([0.4, 0.6, 0.8]), np.asarray(fraction), side="right")


# --------------------------------------------------------------------------- the source
def resolve_json_dir(data_path: str | os.PathLike, version: str, json_dir: str | None) -> Path:
    """Where the JSON tables are: ``json_dir`` (relative to ``data_path`` unless absolute), else
    ``<data_path>/<version>``, as for nuScenes (the official release keeps its tables in a folder
    named like the release, ``v1.01-train``; Kaggle's copy calls it ``train_data``)."""
    data_path = Path(data_path)
    path = Path(json_dir) if json_dir is not None else Path(version)
    path = path if path.is_absolute() else data_path / path
    if not (path / "scene.json").is_file():
        raise LyftSourceError(
            f"lyft {data_path}: no scene.json in {path}; --version names the folder of the JSON tables "
            "under --dataroot (or set the json_dir option)"
        )
    return path


def open_lyft_source(dataroot: str | os.PathLike, version: str = DEFAULT_VERSION,
                     occ_root: str | os.PathLike | None = None, options: dict | None = None) -> LyftSource:
    """The registry's opener (``sources.base.SOURCES``): ``options`` are ``LyftOptions`` fields
    (visibility rule, split file, ...). Lyft has boxes only (task 1), so no ``occ_root``."""
    from cam4docc.config import from_dict

    if occ_root is not None:
        raise SourceError("source 'lyft': has no occupancy labels; drop --occ-root (task 1 only)")
    return LyftSource(dataroot, version, from_dict(LyftOptions, options or {}, "lyft."))


class LyftSource:
    """A Lyft Level 5 download, read with the official ``LyftDataset`` (a ``sources.base.Source``).

    ``data_path``: the folder holding ``images/``, ``lidar/``, ``maps/`` (sample_data and map
    filenames are relative to it); the JSON tables are in ``<data_path>/<version>`` unless the
    ``json_dir`` option says otherwise.
    """

    name = NAME
    has_occupancy = False  # boxes only: task 1
    frame_interval = FRAME_INTERVAL

    def __init__(
        self, data_path: str | os.PathLike, version: str = DEFAULT_VERSION, options: LyftOptions | None = None
    ):
        self.options = options or LyftOptions()
        self.frame_interval = self.options.frame_interval
        self.data_path = Path(data_path)
        self.version = version
        if not self.data_path.is_dir():
            raise LyftSourceError(f"lyft data_path {self.data_path}: not a folder")
        self.json_path = resolve_json_dir(self.data_path, version, self.options.json_dir)
        self.lyft = open_lyft(self.data_path, self.json_path)
        check_unique_tokens({table: getattr(self.lyft, table) for table in self.lyft.table_names}, self.json_path,
                            getattr(self.lyft, "_token2ind", None))
        self._splits = split_scenes(
            [s["name"] for s in self.lyft.scene], self.options.split_file, self.options.split_seed
        )

    def resolved_options(self) -> dict:
        """The options in effect (JSON-able), with the table folder actually used."""
        return {
            **dataclasses.asdict(self.options),
            "cameras": list(self.options.cameras),
            "json_dir": str(self.json_path),
        }

    @property
    def dataroot(self) -> Path:
        return self.data_path

    @property
    def splits(self) -> dict[str, list[str]]:
        return {split: self.scene_names(split) for split in sorted(set(self._splits.values()))}

    def scene_names(self, split: str | None = None) -> list[str]:
        """Sorted names of the scenes of ``split`` (all assigned scenes when None)."""
        return sorted(n for n, s in self._splits.items() if split is None or s == split)

    def scenes(self) -> list[SceneInfo]:
        """Every scene of the tables, with its split (None: in no split), in table order."""
        return [SceneInfo(s["token"], s["name"], self._splits.get(s["name"]), int(s["nbr_samples"]))
                for s in self.lyft.scene]

    def scene(self, token: str) -> SceneRecord:
        """The scene of ``token`` with all its key frames."""
        return self.read_scene(self._get("scene", token, "lyft"))

    def scene_records(self, split: str | None = None) -> Iterator[SceneRecord]:
        """The scenes of ``split`` (``train`` / ``val`` / all assigned when None), by name, as records."""
        by_name = {scene["name"]: scene for scene in self.lyft.scene}
        for name in self.scene_names(split):
            yield self.read_scene(by_name[name])

    def read_scene(self, scene: Mapping) -> SceneRecord:
        """One ``scene`` table record -> SceneRecord with all its key frames in time order."""
        what = f"lyft scene {scene['name']}"
        samples = walk_samples(scene, lambda token: self._get("sample", token, what), what)
        frames = [self.read_key_frame(sample, index) for index, sample in enumerate(samples)]
        self._check_interval(scene, frames)
        return SceneRecord(scene["token"], scene["name"], self._splits.get(scene["name"], ""), tuple(frames))

    def read_key_frame(self, sample: Mapping, index: int) -> KeyFrameRecord:
        what = f"lyft sample {sample['token']}"
        missing = [c for c in (LIDAR, *self.options.cameras) if c not in sample["data"]]
        if missing:
            raise LyftSourceError(f"{what}: no key-frame sample_data for {', '.join(missing)}")
        lidar = self._get("sample_data", sample["data"][LIDAR], what)
        cameras = tuple(self.read_camera(sample["data"][c], what) for c in self.options.cameras)
        annotations = [self._get("sample_annotation", t, what) for t in sample["anns"]]
        return KeyFrameRecord(
            sample_token=sample["token"],
            index=index,
            timestamp=int(round(float(sample["timestamp"]))),
            lidar_token=lidar["token"],
            lidar_path=lidar["filename"],
            global_from_ego=self._pose("ego_pose", lidar["ego_pose_token"], what),
            ego_from_lidar=self._pose("calibrated_sensor", lidar["calibrated_sensor_token"], what),
            cameras=cameras,
            boxes=self.read_boxes(annotations, cameras, what),
        )

    def read_camera(self, token: str, what: str) -> CameraRecord:
        record = self._get("sample_data", token, what)
        calibration = self._get("calibrated_sensor", record["calibrated_sensor_token"], what)
        intrinsic = np.asarray(calibration.get("camera_intrinsic") or [], dtype=np.float64)
        if intrinsic.shape != (3, 3) or not np.all(np.isfinite(intrinsic)):
            raise LyftSourceError(f"{what}: calibrated_sensor {calibration['token']} has no 3 x 3 camera_intrinsic")
        return CameraRecord(
            token=record["token"],
            channel=record["channel"],
            path=record["filename"],
            width=int(record["width"]),
            height=int(record["height"]),
            timestamp=int(round(float(record["timestamp"]))),
            intrinsic=intrinsic,
            ego_from_camera=self._pose("calibrated_sensor", calibration["token"], what),
            global_from_ego=self._pose("ego_pose", record["ego_pose_token"], what),
        )

    def read_boxes(
        self, annotations: list[Mapping], cameras: Sequence[CameraRecord], what: str
    ) -> tuple[BoxRecord, ...]:
        rule = self.options.visibility
        if rule == "image_fraction":
            levels = fraction_to_visibility_level(
                image_fraction(annotations, cameras, self.options.visibility_points_per_axis)
            ).tolist()
        elif rule == "lidar_points":
            unknown = next((a["token"] for a in annotations if a.get("num_lidar_pts") is None), None)
            if unknown is not None:  # silently reading 0 points would drop every newcomer
                raise LyftSourceError(
                    f"{what}: sample_annotation {unknown} has no num_lidar_pts, which visibility=lidar_points "
                    "needs; use visibility=image_fraction or none"
                )
            levels = [4 if int(a["num_lidar_pts"]) >= self.options.min_lidar_points else 1 for a in annotations]
        else:
            levels = [None] * len(annotations)
        boxes = []
        for annotation, level in zip(annotations, levels):
            translation, size = (np.asarray(annotation[k], dtype=np.float64) for k in ("translation", "size"))
            rotation = np.asarray(annotation["rotation"], dtype=np.float64)
            if translation.shape != (3,) or size.shape != (3,) or rotation.shape != (4,) or not (
                np.all(np.isfinite(translation)) and np.all(np.isfinite(size)) and np.all(size > 0)
            ):
                raise LyftSourceError(f"{what}: sample_annotation {annotation['token']} has a malformed box")
            boxes.append(
                BoxRecord(
                    annotation_token=annotation["token"],
                    instance_token=annotation["instance_token"],
                    category=annotation["category_name"],
                    visibility=level,
                    translation=translation,
                    size=size,
                    rotation=rotation,
                    num_lidar_pts=int(annotation.get("num_lidar_pts", 0)),
                )
            )
        return tuple(boxes)

    # ------------------------------------------------------------------ helpers
    def _get(self, table: str, token: str, what: str) -> dict:
        try:
            return self.lyft.get(table, token)
        except KeyError:
            raise LyftSourceError(f"{what}: {table} token {token!r} not found in {self.json_path}") from None

    def _pose(self, table: str, token: str, what: str) -> np.ndarray:
        try:
            return pose_record_to_transform(self._get(table, token, what), table)
        except GeometryError as error:
            raise LyftSourceError(f"{what}: {error}") from error

    def _check_interval(self, scene: Mapping, frames: list[KeyFrameRecord]) -> None:
        if len(frames) < 2:
            return
        measured = float(np.median(np.diff([f.timestamp for f in frames]))) * 1e-6
        if abs(measured - self.frame_interval) > 0.25 * self.frame_interval:
            raise LyftSourceError(
                f"lyft scene {scene['name']}: key frames are {measured:.3f} s apart, not the expected "
                f"{self.frame_interval:.3f} s (5 Hz); set the frame_interval option if this is intended"
            )


def open_lyft(data_path: str | os.PathLike, json_path: str | os.PathLike):
    """``LyftDataset(data_path, json_path)``, quietly, with its failures as LyftSourceError."""
    from lyft_dataset_sdk.lyftdataset import LyftDataset

    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return LyftDataset(data_path=str(data_path), json_path=str(json_path), verbose=False)
    except FileNotFoundError as error:
        raise LyftSourceError(f"lyft tables in {json_path}: {error.strerror}: {error.filename}") from error
    except json.JSONDecodeError as error:
        raise LyftSourceError(f"lyft tables in {json_path}: broken JSON: {error}") from error
    except AssertionError as error:  # the SDK asserts that each map file exists
        raise LyftSourceError(f"lyft {data_path}: {error}") from error
    except (KeyError, IndexError) as error:  # a dangling token in the reverse index
        raise LyftSourceError(f"lyft tables in {json_path}: a record refers to a missing token {error}") from error
