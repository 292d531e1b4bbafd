"""The Occ3D-nuScenes protocol's build: every window of every scene, and each key frame stored once.

``run_occ3d_build(source, out, config)`` (``cam4docc build --protocol occ3d``) writes into ``out``:

- ``frames/<scene>/<sample token>.npz`` (``io.occ3d.write_frame``): the key frame's Occ3D labels
  in its own ego frame, packed (about a tenth of Occ3D's ``labels.npz``), and its boxes;
- ``occ3d_index.json``: the protocol (grid, classes, windows, frames), per key frame its scene,
  index, timestamp, ego pose (``global_from_ego``), LIDAR_TOP sweep (``lidar``: path under the
  dataroot, ``ego_from_lidar``) and cameras, and per window its key frames;
- ``build_config.yaml`` (the resolved ``Occ3DBuildConfig``) and ``build_summary.json``.

Windows (``Occ3DBuildConfig.windows``): ``occworld`` (default) as OccWorld's loader forms them
(``nuScenesSceneDatasetLidarTraverse`` with ``return_len = end_frame + 1``): it loads
Np + Nf + 1 frames a window and starts one at every index up to ``scene length - (Np + Nf + 1)``
exclusive, so a scene of L frames gives L - Np - Nf - 1 windows (28 for 40 frames) and the last
two possible windows of each scene are never scored; ``all``: every window of Np + Nf consecutive
frames (L - Np - Nf + 1). A window's id is ``<scene>_<present index>``, the present being its
Np-th frame. Each future frame is scored in its own ego frame (as OccWorld scores them); a method
that wants its inputs in the present frame moves them with ``io.occ3d.move_to_frame`` and the
stored poses.

Resumable: a frame file that exists is not written again (files are written atomically and
byte-identically), and the index is written last, so a build killed and run again ends equal.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from cam4docc import occ3d
from cam4docc.builder.sequences import sequence_id
from cam4docc.config import save_config, to_dict
from cam4docc.io.atomic import atomic_write_json
from cam4docc.io.occ3d import FrameBoxes, frame_path, write_frame
from cam4docc.io.occ3d_root import FORMAT, INDEX_FILE

WINDOW_MODES = ("occworld", "all")


@dataclasses.dataclass
class Occ3DBuildConfig:
    """``num_past``: input key frames, the present the last of them; ``num_future``: forecast key
    frames; ``windows``: ``occworld`` or ``all`` (module docstring)."""

    num_past: int = occ3d.NUM_PAST
    num_future: int = occ3d.NUM_FUTURE
    windows: str = "occworld"

    def check(self) -> "Occ3DBuildConfig":
        if self.num_past < 1 or self.num_future < 1:
            raise ValueError(f"occ3d.num_past and occ3d.num_future must be >= 1, got {self.num_past}, "
                             f"{self.num_future}")
        if self.windows not in WINDOW_MODES:
            raise ValueError(f"occ3d.windows must be one of {WINDOW_MODES}, got {self.windows!r}")
        return self


def window_starts(num_frames: int, config: Occ3DBuildConfig) -> range:
    """First key-frame indices of a scene's windows (``Occ3DBuildConfig.windows``)."""
    length = config.num_past + config.num_future
    # OccWorld loads Np + Nf + 1 frames a window (one it never uses) and starts them at
    # range(L - (Np + Nf + 1)), one fewer than the windows of that length: two fewer than ``all``
    dropped = 2 if config.windows == "occworld" else 0
    return range(max(0, num_frames - length + 1 - dropped))


def _scene_windows(scene, config: Occ3DBuildConfig) -> dict[str, dict]:
    length = config.num_past + config.num_future
    windows = {}
    for start in window_starts(len(scene.frames), config):
        present = start + config.num_past - 1
        windows[sequence_id(scene.name, present)] = {
            "scene": scene.name, "split": scene.split, "present": present,
            "frames": [f.sample_token for f in scene.frames[start:start + length]]}
    return windows


def _frame_meta(scene, frame) -> dict:
    return {"scene": scene.name, "index": frame.index, "timestamp": frame.timestamp,
            "global_from_ego": np.asarray(frame.global_from_ego).tolist(),
            "lidar": {"path": frame.lidar_path, "ego_from_lidar": np.asarray(frame.ego_from_lidar).tolist()},
            "cameras": [{"channel": c.channel, "path": c.path, "width": c.width, "height": c.height,
                         "intrinsic": np.asarray(c.intrinsic).tolist(),
                         "ego_from_camera": np.asarray(c.ego_from_camera).tolist(),
                         "global_from_ego": np.asarray(c.global_from_ego).tolist()} for c in frame.cameras]}


_SOURCE = None  # the source, set in the parent before forking workers


def _build_scene(job: tuple[str, str]) -> dict[str, Any]:
    """One scene: its frames written (those not on disk yet), its frame records and windows."""
    token, out = job
    scene = _SOURCE.scene(token)
    _SOURCE.check_scene(scene)
    written, existing, size = 0, 0, 0
    for frame in scene.frames:
        path = frame_path(out, scene.name, frame.sample_token)
        if path.exists():
            existing += 1
            continue
        size += write_frame(path, _SOURCE.read_labels(scene, frame), FrameBoxes.from_records(frame.boxes))
        written += 1
    return {"frames": {f.sample_token: _frame_meta(scene, f) for f in scene.frames}, "written": written,
            "existing": existing, "bytes": size, "scene": scene}


def run_occ3d_build(source, out, config: Occ3DBuildConfig, workers: int = 1, progress: bool = True) -> dict:
    """Build every scene of ``source`` (an ``Occ3DSource``) that is in a split into ``out``;
    returns the summary (also ``out/build_summary.json``)."""
    global _SOURCE
    config.check()
    started = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, out / "build_config.yaml")
    infos = sorted((info for info in source.scenes() if info.split is not None), key=lambda info: info.name)
    jobs = [(info.token, str(out)) for info in infos]
    _SOURCE = source
    results = []
    try:
        bar = tqdm(total=len(jobs), unit="scene", desc="build occ3d", disable=not progress)
        if workers > 1 and len(jobs) > 1 and "fork" in multiprocessing.get_all_start_methods():
            with multiprocessing.get_context("fork").Pool(min(workers, len(jobs))) as pool:
                for result in pool.imap(_build_scene, jobs):
                    results.append(result)
                    bar.update()
        else:
            for job in jobs:
                results.append(_build_scene(job))
                bar.update()
        bar.close()
    finally:
        _SOURCE = None
    frames, windows = {}, {}
    for result in results:
        frames.update(result["frames"])
        windows.update(_scene_windows(result["scene"], config))
    splits: dict[str, list[str]] = {}
    for sid, window in windows.items():
        splits.setdefault(window["split"], []).append(sid)
    index = {"format": FORMAT, "format_version": 1,
             "protocol": {"grid": {"lower": list(occ3d.GRID.lower), "upper": list(occ3d.GRID.upper),
                                   "voxel_size": occ3d.GRID.voxel_size},
                          "classes": list(occ3d.CLASS_NAMES), "free": occ3d.FREE, **to_dict(config),
                          "frame_interval": source.frame_interval,
                          "scored_in": "each future key frame's own ego frame (OccWorld)"},
             "source": {"name": source.name, "version": source.version, "dataroot": str(source.dataroot),
                        **source.resolved_options()},
             "splits": {split: sorted(ids) for split, ids in sorted(splits.items())},
             "sequences": dict(sorted(windows.items())), "frames": frames}
    atomic_write_json(out / INDEX_FILE, index)
    seconds = time.perf_counter() - started
    written = sum(r["written"] for r in results)
    summary = {"protocol": "occ3d", "out": str(out), "scenes": len(results), "key_frames": len(frames),
               "frames_written": written, "frames_existing": sum(r["existing"] for r in results),
               "bytes_written": sum(r["bytes"] for r in results),
               "bytes_per_frame": round(sum(r["bytes"] for r in results) / written) if written else None,
               "sequences": {split: len(ids) for split, ids in index["splits"].items()},
               "seconds": round(seconds, 3), "config": to_dict(config)}
    atomic_write_json(out / "build_summary.json", summary)
    return summary


def run_from_arguments(args) -> int:
    """``cam4docc build --protocol occ3d``: the build of ``args`` (builder.cli), its summary printed."""
    import json

    from cam4docc.config import load_section
    from cam4docc.errors import UserError
    from cam4docc.io.occ3d import Occ3DFormatError
    from cam4docc.sources import SourceError
    from cam4docc.sources.occ3d import open_occ3d

    try:
        config = load_section(Occ3DBuildConfig, args.config, "occ3d", args.overrides).check()
        source = open_occ3d(args.dataroot, args.version, args.occ3d_root)
        summary = run_occ3d_build(source, args.out, config, workers=args.workers, progress=not args.no_progress)
    except (ValueError, SourceError, Occ3DFormatError) as error:
        raise UserError(str(error)) from error
    print(json.dumps({k: summary[k] for k in ("key_frames", "frames_written", "frames_existing", "bytes_per_frame",
                                              "sequences", "seconds")}))
    return 0
