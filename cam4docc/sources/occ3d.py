"""Occ3D-nuScenes as a label source: nuScenes (poses, cameras, boxes) through the devkit and each
key frame's ``<gts_root>/<scene name>/<sample token>/labels.npz`` (``cam4docc.io.occ3d``).

``Occ3DSource(dataroot, version, gts_root)`` is a ``sources.base.Source`` (its records are the
nuScenes ones, ``NuScenesSource``) with ``labels_path`` and ``read_labels`` per key frame. Every
key frame of every scene needs its file; ``check_scene`` names the first missing one before a
build writes anything for that scene.
"""

from __future__ import annotations

import os
from pathlib import Path

from cam4docc.io.occ3d import Occ3DFormatError, Occ3DLabels, read_labels
from cam4docc.io.paths import UnsafePathError, safe_name
from cam4docc.sources.base import SourceError
from cam4docc.sources.nuscenes import NuScenesSource
from cam4docc.sources.records import KeyFrameRecord, SceneRecord


class Occ3DSource(NuScenesSource):
    """nuScenes with Occ3D-nuScenes labels under ``gts_root`` (its ``gts/`` folder)."""

    name = "occ3d"

    def __init__(self, dataroot: str | os.PathLike, version: str, gts_root: str | os.PathLike):
        super().__init__(dataroot, version)
        self.gts_root = Path(gts_root)
        if not self.gts_root.is_dir():
            raise SourceError(f"Occ3D root {self.gts_root}: no such folder (Occ3D-nuScenes' gts/)")

    def resolved_options(self) -> dict:
        return {"gts_root": str(self.gts_root)}

    def labels_path(self, scene_name: str, sample_token: str) -> Path:
        """``<gts_root>/<scene name>/<sample token>/labels.npz`` (each a plain path component)."""
        try:
            return (self.gts_root / safe_name(scene_name, "scene name (scene.json)")
                    / safe_name(sample_token, "sample token (sample.json)") / "labels.npz")
        except UnsafePathError as error:
            raise SourceError(str(error)) from error

    def read_labels(self, scene: SceneRecord, frame: KeyFrameRecord) -> Occ3DLabels:
        """Key frame ``frame`` of ``scene``: its Occ3D labels; Occ3DFormatError naming the file."""
        return read_labels(self.labels_path(scene.name, frame.sample_token))

    def check_scene(self, scene: SceneRecord) -> None:
        """Occ3DFormatError naming the first key frame of ``scene`` without a labels file."""
        for frame in scene.frames:
            path = self.labels_path(scene.name, frame.sample_token)
            if not path.is_file():
                raise Occ3DFormatError(f"{path}: Occ3D labels file not found (scene {scene.name}, key frame "
                                       f"{frame.index}, sample {frame.sample_token})")


def open_occ3d(dataroot: str | os.PathLike, version: str, gts_root: str | os.PathLike | None = None) -> Occ3DSource:
    """The source on ``dataroot``/``version`` with labels under ``gts_root`` (default ``<dataroot>/gts``)."""
    return Occ3DSource(dataroot, version, gts_root if gts_root is not None else Path(dataroot) / "gts")
