"""Reading a built Occ3D root (``cam4docc build --protocol occ3d``): its windows, their key frames
and poses. ``Occ3DRoot(root)``; every error names the file (``Occ3DFormatError``)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from cam4docc import geometry as geo
from cam4docc.io.occ3d import FrameBoxes, Occ3DFormatError, Occ3DLabels, frame_path, read_frame

INDEX_FILE = "occ3d_index.json"
FORMAT = "cam4docc-occ3d"


class Occ3DRoot:
    """A built Occ3D root. ``num_past`` input frames (the present the last), ``num_future``
    forecast frames; ``sequences(split)`` the window ids; per window its frames' labels and poses."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        path = self.root / INDEX_FILE
        if not path.is_file():
            raise Occ3DFormatError(f"{path}: not found (is {self.root} built with cam4docc build --protocol occ3d?)")
        try:
            self.index = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise Occ3DFormatError(f"{path}: broken JSON: {error}") from error
        if not isinstance(self.index, dict) or self.index.get("format") != FORMAT:
            raise Occ3DFormatError(f"{path}: not a {FORMAT} index")
        try:
            protocol = self.index["protocol"]
            self.num_past, self.num_future = int(protocol["num_past"]), int(protocol["num_future"])
            self.frame_interval = float(protocol["frame_interval"])
            self.windows_mode = protocol["windows"]
            self._sequences, self._frames = self.index["sequences"], self.index["frames"]
        except (KeyError, TypeError, ValueError) as error:
            raise Occ3DFormatError(f"{path}: malformed index ({type(error).__name__}: {error})") from None

    def sequences(self, split: str | None = None) -> list[str]:
        """The window ids of ``split`` (all splits when None), sorted."""
        if split is None:
            return sorted(self._sequences)
        if split not in self.index["splits"]:
            raise Occ3DFormatError(f"{self.root / INDEX_FILE}: no split {split!r} "
                                   f"(has {', '.join(self.index['splits']) or 'none'})")
        return list(self.index["splits"][split])

    def window(self, sequence_id: str) -> dict:
        try:
            return self._sequences[sequence_id]
        except KeyError:
            raise Occ3DFormatError(f"{self.root / INDEX_FILE}: no window {sequence_id!r}") from None

    def frame_tokens(self, sequence_id: str) -> list[str]:
        """The window's Np + Nf sample tokens, in time order (the present at ``num_past - 1``)."""
        return list(self.window(sequence_id)["frames"])

    def frame(self, token: str, with_boxes: bool = False) -> Occ3DLabels | tuple[Occ3DLabels, FrameBoxes]:
        return read_frame(frame_path(self.root, self._frames[token]["scene"], token), with_boxes=with_boxes)

    def global_from_ego(self, token: str) -> np.ndarray:
        return np.asarray(self._frames[token]["global_from_ego"], np.float64)

    def timestamp(self, token: str) -> int:
        return int(self._frames[token]["timestamp"])

    def cameras(self, token: str) -> list[dict]:
        """The key frame's six cameras: channel, path (under the dataroot), size, intrinsic,
        ego_from_camera and the image's own global_from_ego."""
        return list(self._frames[token]["cameras"])

    def lidar(self, token: str) -> dict | None:
        """The key frame's LIDAR_TOP sweep: ``path`` (under the dataroot) and ``ego_from_lidar``
        (4 x 4, metres); None for a root built before the index recorded it."""
        return self._frames[token].get("lidar")

    def dataroot(self) -> Path:
        """The dataset the root was built from (camera and LiDAR paths are relative to it): the
        index's ``source.dataroot``, taken relative to the working folder, else to the root."""
        stored = Path(str(self.index.get("source", {}).get("dataroot", "")))
        if stored.is_absolute() or stored.is_dir() or not (self.root / stored).is_dir():
            return stored
        return self.root / stored

    def target_from_frame(self, target: str, source: str) -> np.ndarray:
        """4 x 4: the ego frame of key frame ``source`` -> that of ``target``."""
        return geo.invert_transform(self.global_from_ego(target)) @ self.global_from_ego(source)

    def future(self, sequence_id: str) -> Occ3DLabels:
        """The window's future frames, each in its own ego frame: ``semantics`` Nf x X x Y x Z
        uint8 and the masks Nf x X x Y x Z bool (what the protocol scores)."""
        frames = [self.frame(token) for token in self.frame_tokens(sequence_id)[self.num_past:]]
        return Occ3DLabels(np.stack([f.semantics for f in frames]), np.stack([f.mask_lidar for f in frames]),
                           np.stack([f.mask_camera for f in frames]))

    def past(self, sequence_id: str) -> np.ndarray:
        """The window's input frames' semantics ``Np x X x Y x Z`` uint8, each in its own ego frame."""
        return np.stack([self.frame(token).semantics for token in self.frame_tokens(sequence_id)[:self.num_past]])
