"""``generate``: write a whole synthetic dataset (see the package docstring for the layout)."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import shutil
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cam4docc.config import ConfigError, from_dict
from cam4docc.io.atomic import atomic_write_json, atomic_write_text
from cam4docc.synthetic.layout import build_world
from cam4docc.synthetic.nuscenes_format import OCCUPANCY_DIR, TABLES, render_scene, static_tables
from cam4docc.synthetic.world import SceneWorld, WorldOptions

#: preset -> (number of scenes, version, options)
PRESETS: dict[str, tuple[int, str, WorldOptions]] = {
    "mini": (4, "v1.0-mini", WorldOptions(frames_per_scene=12, image_size=(90, 160), lidar_azimuth_steps=512,
                                          num_lane_agents=14, num_parked=10, num_pedestrians=12, num_cross_agents=3,
                                          static_density=0.7)),
    "full": (10, "v1.0-trainval", WorldOptions()),
}
#: Paths a generated dataset consists of (``overwrite`` removes exactly these).
OUTPUTS = ("samples", "maps", OCCUPANCY_DIR, "gts", "README", "synth_config.json", "synth_result.json")


@dataclasses.dataclass
class SynthInfo:
    """What ``generate`` wrote: load it with ``NuScenes(version=info.version, dataroot=info.dataroot)``."""

    version: str
    dataroot: Path
    occupancy_root: Path  # dataroot / "nuScenes-Occupancy"
    splits: dict[str, list[str]]  # "train" / "val" -> scene names
    seed: int
    preset: str
    options: WorldOptions
    scene_names: list[str]

    def worlds(self) -> list[SceneWorld]:
        """Rebuild the scenes' worlds (deterministic) — the ground truth behind the files."""
        return [build_world(self.seed, i, self.options, name) for i, name in enumerate(self.scene_names)]


def _scene_names(count: int) -> list[str]:
    return [f"scene-{i + 1:04d}" for i in range(count)]


def split_scenes(names: list[str]) -> dict[str, list[str]]:
    """About 80 % train / 20 % val (at least one val scene when there are two or more).
    A single scene is listed in both, so that either consumer finds it."""
    if len(names) == 1:
        return {"train": list(names), "val": list(names)}
    num_val = max(1, int(round(0.2 * len(names))))
    return {"train": names[:-num_val], "val": names[-num_val:]}


def _write_tables(out: Path, version: str, results: list[dict], splits: dict[str, list[str]]) -> None:
    tables = static_tables()
    for name in TABLES:
        tables.setdefault(name, [])
        for result in results:
            tables[name].extend(result["tables"].get(name, []))
    for name in TABLES:
        atomic_write_json(out / version / f"{name}.json", tables[name])
    atomic_write_json(out / version / "splits.json", splits)


def write_worlds(out_dir, worlds: list[SceneWorld], seed: int = 0, version: str = "v1.0-mini",
                 splits: dict[str, list[str]] | None = None) -> list[dict]:
    """Render hand-made ``worlds`` (e.g. ``layout.custom_world``) as one nuScenes dataset in
    ``out_dir``; returns each scene's stats. ``splits`` defaults to ``split_scenes``."""
    out = Path(out_dir)
    results = [render_scene(world, seed, out) for world in worlds]
    _write_tables(out, version, results, splits or split_scenes([world.name for world in worlds]))
    return [result["stats"] for result in results]


def _render_one(args):
    seed, index, options, name, dataroot = args
    world = build_world(seed, index, options, name)
    return render_scene(world, seed, dataroot)


def generate(out_dir, preset: str = "mini", seed: int = 0, num_scenes: int | None = None, overwrite: bool = False,
             version: str | None = None, workers: int = 1, progress: bool = True, **options) -> SynthInfo:
    """Write a synthetic nuScenes-format world into ``out_dir`` and return its ``SynthInfo``.

    ``preset`` is ``mini`` (4 scenes x 12 key frames, 90 x 160 images) or ``full`` (10 x 40,
    1600 x 900, >= 40 annotated objects per key frame); ``options`` override ``WorldOptions``
    fields (e.g. ``frames_per_scene=8, image_size=(90, 160), constant_velocity=True``).
    Raises ValueError for bad parameters and FileExistsError for a non-empty ``out_dir``
    without ``overwrite``.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    default_scenes, default_version, base = PRESETS[preset]
    known = {f.name for f in dataclasses.fields(WorldOptions)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"unknown synthetic world option(s): {', '.join(unknown)} (known: {', '.join(sorted(known))})")
    merged = dataclasses.asdict(base)
    merged.update(options)
    try:
        opts = from_dict(WorldOptions, merged).check()  # type-checks every option, naming it
    except ConfigError as error:
        raise ValueError(f"invalid synthetic world option: {error}") from error
    num_scenes = default_scenes if num_scenes is None else num_scenes
    if not isinstance(num_scenes, int) or not 1 <= num_scenes <= 10000:
        raise ValueError(f"num_scenes must be an integer in 1..10000, got {num_scenes!r}")
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    version = version or default_version
    if not version or "/" in version or version.startswith("."):
        raise ValueError(f"version must be a plain folder name like v1.0-mini, got {version!r}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a directory")
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(
                f"{out}: directory is not empty (pass --overwrite to replace a synthetic world there)"
            )
        for name in OUTPUTS + (version,):
            path = out / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    names = _scene_names(num_scenes)
    jobs = [(seed, i, opts, name, str(out)) for i, name in enumerate(names)]
    if workers > 1 and num_scenes > 1:
        with concurrent.futures.ProcessPoolExecutor(max_workers=min(workers, num_scenes)) as pool:
            results = list(
                tqdm(pool.map(_render_one, jobs), total=len(jobs), desc="synth scenes", disable=not progress)
            )
    else:
        results = [_render_one(job) for job in tqdm(jobs, desc="synth scenes", disable=not progress)]
    splits = split_scenes(names)
    _write_tables(out, version, results, splits)
    elapsed = time.perf_counter() - started
    config = {"preset": preset, "seed": seed, "num_scenes": num_scenes, "version": version,
              "options": dataclasses.asdict(opts)}
    atomic_write_json(out / "synth_config.json", config)
    per_frame = [n for result in results for n in result["stats"]["objects_per_key_frame"]]
    atomic_write_json(out / "synth_result.json", {
        "version": version, "scenes": num_scenes, "key_frames": len(per_frame),
        "seconds": round(elapsed, 3), "seconds_per_key_frame": round(elapsed / max(len(per_frame), 1), 4),
        "annotated_objects_per_key_frame": {"mean": float(np.mean(per_frame)), "min": int(np.min(per_frame))},
        "splits": splits, "per_scene": [result["stats"] for result in results]})
    atomic_write_text(out / "README", (
        "SYNTHETIC DATA - procedurally generated by `cam4docc synth`; not recorded by any vehicle.\n"
        f"nuScenes v1.0 format ({version}), loadable with nuscenes-devkit: NuScenes('{version}', dataroot=<here>).\n"
        f"Scene split: {version}/splits.json. Occupancy labels: {OCCUPANCY_DIR}/scene_<scene_token>/occupancy/"
        "<lidar_token>.npy.\nMaps are driveable-area masks of each scene's own world (2 m per pixel).\n"
        f"Generator settings: synth_config.json; timings and counts: synth_result.json.\n"))
    return SynthInfo(version, out, out / OCCUPANCY_DIR, splits, seed, preset, opts, names)
