"""nuScenes through the official nuscenes-devkit -> ``cam4docc.sources.records``.

``NuScenesSource(dataroot, version, occ_root)`` loads the tables once; ``scenes()`` lists the
scenes with their split and ``scene(token)`` returns one ``SceneRecord``: per key frame the
timestamp, the LIDAR_TOP ego pose and calibration, the six cameras (file, size, intrinsics,
calibration and each image's own ego pose) and the boxes (global frame).

Splits: ``<dataroot>/<version>/splits.json`` ({"train": [scene names], "val": [...]}) when it
exists (the synthetic world writes one), else nuScenes' official split
(``nuscenes.utils.splits``: mini_train/mini_val for ``*mini*`` versions, test for ``*test*``,
train/val otherwise). A scene in no split has split None.
"""

from __future__ import annotations

import functools
import json
import os
import warnings
from pathlib import Path

import numpy as np

from cam4docc import geometry
from cam4docc.io.paths import UnsafePathError, safe_name
from cam4docc.sources.base import SceneInfo, SourceError, check_unique_tokens, no_options, walk_samples
from cam4docc.sources.records import BoxRecord, CameraRecord, KeyFrameRecord, SceneRecord

CAMERA_CHANNELS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
NUSCENES_TABLES = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
    "scene", "sample", "sample_data", "sample_annotation", "map",
)


def occupancy_file(scene_token: str, lidar_token: str) -> Path:
    """The nuScenes-Occupancy file of a key frame relative to the occupancy root (its scene's and
    its LIDAR_TOP sample_data's tokens). Both tokens become file names, so each must be a plain
    name (``io.paths.safe_name``): a token like ``../../x`` would reach outside the root."""
    scene_folder = safe_name(f"scene_{scene_token}", f"scene {scene_token!r}: token (scene.json)")
    file_name = safe_name(f"{lidar_token}.npy", f"sample_data {lidar_token!r}: LIDAR_TOP token (sample_data.json)")
    return Path(scene_folder) / "occupancy" / file_name


def occupancy_path(occ_root: str | os.PathLike, scene_token: str, lidar_token: str) -> Path:
    """The nuScenes-Occupancy file of a key frame under ``occ_root`` (``occupancy_file``)."""
    return Path(occ_root) / occupancy_file(scene_token, lidar_token)


def read_splits_file(path: str | os.PathLike) -> dict[str, list[str]]:
    """``splits.json`` {"train": [scene names], "val": [...]} -> dict; SourceError naming the file."""
    try:
        data = json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise SourceError(f"{path}: broken JSON: {error}") from error
    if not isinstance(data, dict) or not all(
        isinstance(v, list) and all(isinstance(n, str) for n in v) for v in data.values()
    ):
        raise SourceError(f"{path}: expected {{split: [scene names]}}")
    seen: dict[str, str] = {}
    for split, names in data.items():
        for name in names:
            if seen.setdefault(name, split) != split:  # the synthetic one-scene world lists its scene in both
                warnings.warn(f"{path}: scene {name!r} is in both {seen[name]!r} and {split!r}; "
                              f"it is built into {split!r} only", stacklevel=2)
    return {split: sorted(names) for split, names in data.items()}


def official_splits(version: str) -> dict[str, list[str]]:
    """nuScenes' official scene split for a version string."""
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes()
    if "mini" in version:
        return {"train": sorted(splits["mini_train"]), "val": sorted(splits["mini_val"])}
    if "test" in version:
        return {"test": sorted(splits["test"])}
    return {"train": sorted(splits["train"]), "val": sorted(splits["val"])}


def open_nuscenes(dataroot: str | os.PathLike, version: str, occ_root: str | os.PathLike | None = None,
                  options: dict | None = None) -> NuScenesSource:
    """The registry's opener (``sources.base.SOURCES``); nuScenes takes no named options."""
    no_options("nuscenes", options)
    return NuScenesSource(dataroot, version, occ_root)


class NuScenesSource:
    """A nuScenes dataset (and, with ``occ_root``, its nuScenes-Occupancy files) as records
    (a ``sources.base.Source``)."""

    name = "nuscenes"
    frame_interval = 0.5  # seconds: key frames at 2 Hz
    camera_channels = CAMERA_CHANNELS

    def __init__(self, dataroot: str | os.PathLike, version: str, occ_root: str | os.PathLike | None = None):
        self.dataroot = Path(dataroot)
        self.version = version
        self.occ_root = Path(occ_root) if occ_root is not None else None
        if not self.dataroot.is_dir():
            raise SourceError(f"dataroot {self.dataroot}: no such folder")
        if not (self.dataroot / version).is_dir():
            raise SourceError(
                f"dataroot {self.dataroot}: no version folder {version!r} (expected {self.dataroot / version})"
            )
        if self.occ_root is not None and not self.occ_root.is_dir():
            raise SourceError(f"occupancy root {self.occ_root}: no such folder")
        self.devkit = self._open_devkit()
        check_unique_tokens({table: getattr(self.devkit, table) for table in NUSCENES_TABLES}, self.dataroot / version,
                            getattr(self.devkit, "_token2ind", None))
        splits_file = self.dataroot / version / "splits.json"
        self.splits = read_splits_file(splits_file) if splits_file.exists() else official_splits(version)
        self._split_of = {name: split for split, names in self.splits.items() for name in names}

    @property
    def has_occupancy(self) -> bool:
        return self.occ_root is not None

    def resolved_options(self) -> dict:
        return {}

    def _open_devkit(self):
        from nuscenes.nuscenes import NuScenes

        table_root = self.dataroot / self.version
        for table in NUSCENES_TABLES:
            if not (table_root / f"{table}.json").is_file():
                raise SourceError(f"{table_root / (table + '.json')}: missing nuScenes table")
        try:
            return NuScenes(version=self.version, dataroot=str(self.dataroot), verbose=False)
        except (json.JSONDecodeError, UnicodeDecodeError):  # random bytes: not even text
            raise SourceError(self._broken_table(table_root)) from None
        except (KeyError, AssertionError, IndexError, TypeError, ValueError, OSError) as error:
            raise SourceError(
                f"{table_root}: cannot load the nuScenes tables: {type(error).__name__}: {error}"
            ) from error

    @staticmethod
    def _broken_table(table_root: Path) -> str:
        for table in NUSCENES_TABLES:
            path = table_root / f"{table}.json"
            try:
                json.loads(path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as error:
                return f"{path}: broken JSON: {error}"
        return f"{table_root}: broken JSON in a nuScenes table"

    # ----------------------------------------------------------------------- listing
    def scenes(self) -> list[SceneInfo]:
        """Every scene of the version, in table order."""
        return [
            SceneInfo(s["token"], s["name"], self._split_of.get(s["name"]), int(s["nbr_samples"]))
            for s in self.devkit.scene
        ]

    # ----------------------------------------------------------------------- one scene
    def scene(self, token: str) -> SceneRecord:
        """All key frames of scene ``token`` as records (SourceError naming a bad record)."""
        nusc = self.devkit
        try:
            scene = nusc.get("scene", token)
        except KeyError:
            raise SourceError(f"scene {token}: not in {self.dataroot / self.version}/scene.json") from None
        try:
            samples = walk_samples(scene, functools.partial(nusc.get, "sample"), f"scene {scene['name']}")
        except KeyError as error:
            raise SourceError(f"scene {scene['name']}: its chain of samples names a missing sample {error}") from None
        frames = []
        for sample in samples:
            try:
                frames.append(self._key_frame(sample, len(frames), scene))
            except KeyError as error:
                raise SourceError(f"scene {scene['name']}, sample {sample['token']}: missing record {error}") from error
            except (geometry.GeometryError, UnsafePathError) as error:
                raise SourceError(f"scene {scene['name']}, sample {sample['token']}: {error}") from error
        return SceneRecord(
            token=token, name=scene["name"], split=self._split_of.get(scene["name"]), frames=tuple(frames)
        )

    def _key_frame(self, sample: dict, index: int, scene: dict) -> KeyFrameRecord:
        nusc = self.devkit
        if "LIDAR_TOP" not in sample["data"]:
            raise SourceError(f"scene {scene['name']}, sample {sample['token']}: no LIDAR_TOP sample_data")
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        cameras = []
        for channel in self.camera_channels:
            if channel not in sample["data"]:
                raise SourceError(f"scene {scene['name']}, sample {sample['token']}: no {channel} sample_data")
            cameras.append(self._camera(nusc.get("sample_data", sample["data"][channel]), channel))
        boxes = tuple(self._box(nusc.get("sample_annotation", token)) for token in sample["anns"])
        # checked with or without --occ-root: the tokens are stored in the built metadata, and
        # whoever reads the nuScenes-Occupancy layout joins them into a path
        occupancy = occupancy_file(scene["token"], lidar["token"])
        return KeyFrameRecord(
            sample_token=sample["token"],
            index=index,
            timestamp=int(sample["timestamp"]),
            lidar_token=lidar["token"],
            lidar_path=lidar["filename"],
            global_from_ego=geometry.pose_record_to_transform(
                nusc.get("ego_pose", lidar["ego_pose_token"]), "ego_pose"
            ),
            ego_from_lidar=geometry.pose_record_to_transform(
                nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"]), "calibrated_sensor"
            ),
            cameras=tuple(cameras),
            boxes=boxes,
            occupancy_path=str(self.occ_root / occupancy) if self.occ_root else None,
        )

    def _camera(self, record: dict, channel: str) -> CameraRecord:
        nusc = self.devkit
        calibration = nusc.get("calibrated_sensor", record["calibrated_sensor_token"])
        intrinsic = np.asarray(calibration["camera_intrinsic"], dtype=np.float64)
        if intrinsic.shape != (3, 3) or not np.all(np.isfinite(intrinsic)):
            raise SourceError(
                f"calibrated_sensor {calibration['token']} ({channel}): camera_intrinsic is not a finite 3 x 3"
            )
        return CameraRecord(
            token=record["token"],
            channel=channel,
            path=record["filename"],
            width=int(record["width"]),
            height=int(record["height"]),
            timestamp=int(record["timestamp"]),
            intrinsic=intrinsic,
            ego_from_camera=geometry.pose_record_to_transform(calibration, "calibrated_sensor"),
            global_from_ego=geometry.pose_record_to_transform(
                nusc.get("ego_pose", record["ego_pose_token"]), "ego_pose"
            ),
        )

    def _box(self, record: dict) -> BoxRecord:
        translation = np.asarray(record["translation"], dtype=np.float64)
        size = np.asarray(record["size"], dtype=np.float64)
        rotation = np.asarray(record["rotation"], dtype=np.float64)
        if translation.shape != (3,) or size.shape != (3,) or rotation.shape != (4,) or not (
            np.all(np.isfinite(translation)) and np.all(np.isfinite(size)) and np.all(size > 0)
        ):
            raise SourceError(f"sample_annotation {record['token']}: translation/size/rotation malformed or not finite")
        try:
            geometry.quaternion_to_matrix(rotation)
        except geometry.GeometryError as error:  # a zero or non-finite quaternion: name the annotation
            raise SourceError(f"sample_annotation {record['token']}: {error}") from error
        visibility = record.get("visibility_token")
        return BoxRecord(
            annotation_token=record["token"],
            instance_token=record["instance_token"],
            category=record["category_name"],
            visibility=int(visibility) if visibility not in (None, "") else None,
            translation=translation,
            size=size,
            rotation=rotation,
            num_lidar_pts=int(record.get("num_lidar_pts", 0)),
        )
