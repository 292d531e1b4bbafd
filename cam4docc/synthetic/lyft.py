"""The synthetic world in the Lyft Level 5 layout (``cam4docc synth --format lyft``).

The world is the nuScenes-format synthetic world (``cam4docc.synthetic.generate``), simulated at
Lyft's 5 Hz key-frame rate, then rewritten the way a Lyft download looks, so that the official
``lyft_dataset_sdk.LyftDataset(data_path, json_path)`` loads it unmodified::

    OUT/v1.01-train/*.json    the 13 tables (category names are Lyft's: car, other_vehicle, ...)
    OUT/images/<token>.jpeg   camera images
    OUT/lidar/<token>.bin     LIDAR_TOP point clouds, float32 x 5 (x, y, z, intensity, ring)
    OUT/maps/<name>.png       map rasters (the SDK only checks that they exist)
    OUT/synth_config.json     the generator's settings; synth_result.json: counts and timings

What changes against the nuScenes tables: categories are renamed to Lyft's flat names
(``nuscenes_to_lyft_category``); annotations of classes Lyft does not label (barriers, cones, ...) are
dropped with their instances; Lyft has no visibility annotation, so ``visibility_token`` is removed
and the visibility table is empty; sample_data files move to Lyft's folders.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from cam4docc.io.atomic import atomic_write_json

#: Folder of the JSON tables, named like the official release's (``--version`` of the builder).
LYFT_VERSION = "v1.01-train"
#: Key-frame spacing of the Lyft-format world (s): Lyft annotates at 5 Hz.
LYFT_FRAME_INTERVAL = 0.2


def nuscenes_to_lyft_category(name: str) -> str | None:
    """A nuScenes category name -> the Lyft category of the same objects, or None when Lyft does
    not annotate them (``movable_object.*``, ``static_object.*``)."""
    if name.startswith("vehicle.bus"):
        return "bus"
    if name.startswith("vehicle.emergency"):
        return "emergency_vehicle"
    if name in ("vehicle.construction", "vehicle.trailer"):
        return "other_vehicle"
    if name.startswith("human.pedestrian"):
        return "pedestrian"
    if name.startswith("animal"):
        return "animal"
    simple = {
        "vehicle.car": "car",
        "vehicle.truck": "truck",
        "vehicle.motorcycle": "motorcycle",
        "vehicle.bicycle": "bicycle",
    }
    return simple.get(name)


@dataclasses.dataclass
class LyftWorldInfo:
    """What ``convert_to_lyft`` / ``generate_lyft`` wrote: load it with
    ``LyftDataset(data_path=info.dataroot, json_path=info.dataroot / info.version)``."""

    version: str  # the tables' folder under dataroot (``cam4docc build --version``)
    dataroot: Path
    num_scenes: int
    num_samples: int
    num_annotations: int
    dropped_annotations: int  # of categories Lyft does not annotate
    frame_interval: float  # median key-frame spacing found, seconds

    @property
    def json_dir(self) -> Path:
        return self.dataroot / self.version

    def to_json(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "dataroot": str(self.dataroot)}


def _read_tables(table_dir: Path) -> dict[str, list[dict]]:
    names = (
        "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
        "scene", "sample", "sample_data", "sample_annotation", "map",
    )
    tables = {}
    for name in names:
        path = table_dir / f"{name}.json"
        try:
            tables[name] = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: nuScenes table missing; not a nuScenes-format world") from None
    return tables


def _place(source: Path, target: Path) -> None:
    """Hard-link (cheap, same disk) or copy ``source`` to ``target``."""
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(source, target)
    except OSError:
        shutil.copyfile(source, target)


def convert_to_lyft(
    nuscenes_root: str | os.PathLike, version: str, out_dir: str | os.PathLike, lyft_version: str = LYFT_VERSION
) -> LyftWorldInfo:
    """Rewrite a nuScenes-format world (``<nuscenes_root>/<version>/*.json`` + its files) in the
    Lyft layout under ``out_dir``, tables in ``out_dir/<lyft_version>/`` (``out_dir`` must not
    exist yet or be empty; it appears complete or not at all)."""
    source_root, out_dir = Path(nuscenes_root), Path(out_dir)
    tables = _read_tables(source_root / version)
    work = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        # categories: rename, drop those Lyft lacks, with their instances and annotations
        lyft_name = {c["token"]: nuscenes_to_lyft_category(c["name"]) for c in tables["category"]}
        categories = {}
        for record in tables["category"]:
            name = lyft_name[record["token"]]
            if name is not None and name not in categories:
                categories[name] = {"token": record["token"], "name": name, "description": f"synthetic {name}"}
        category_token = {token: categories[name]["token"] for token, name in lyft_name.items() if name}
        instances = []
        for record in tables["instance"]:
            if record["category_token"] in category_token:
                instances.append({**record, "category_token": category_token[record["category_token"]]})
        kept = {r["token"] for r in instances}
        annotations = [
            {k: v for k, v in r.items() if k != "visibility_token"}
            for r in tables["sample_annotation"]
            if r["instance_token"] in kept
        ]
        # files: Lyft's folders, flat names
        sample_data = []
        for record in tables["sample_data"]:
            source = source_root / record["filename"]
            suffix = ".bin" if record["filename"].endswith(".bin") else Path(record["filename"]).suffix
            folder = "lidar" if suffix == ".bin" else "images"
            suffix = ".jpeg" if suffix in (".jpg", ".jpeg") else suffix
            filename = f"{folder}/{record['token']}{suffix}"
            if source.is_file():  # sweeps may have been written without files
                _place(source, work / filename)
            elif record["is_key_frame"]:
                raise FileNotFoundError(f"{source}: key-frame file of sample_data {record['token']} missing")
            sample_data.append({**record, "filename": filename, "fileformat": suffix.lstrip(".")})
        maps = []
        for record in tables["map"]:
            filename = f"maps/{Path(record['filename']).name}"
            _place(source_root / record["filename"], work / filename)
            maps.append({**record, "filename": filename})
        lyft_tables = {
            **tables,
            "category": list(categories.values()),
            "visibility": [],
            "instance": instances,
            "sample_annotation": annotations,
            "sample_data": sample_data,
            "map": maps,
        }
        json_dir = work / lyft_version
        json_dir.mkdir()
        for name, records in lyft_tables.items():
            (json_dir / f"{name}.json").write_text(json.dumps(records))
        timestamps: dict[str, list[int]] = {}
        for record in sorted(tables["sample"], key=lambda r: r["timestamp"]):
            timestamps.setdefault(record["scene_token"], []).append(record["timestamp"])
        gaps = sorted(b - a for ts in timestamps.values() for a, b in zip(ts, ts[1:]))
        info = LyftWorldInfo(
            version=lyft_version,
            dataroot=out_dir.resolve(),
            num_scenes=len(tables["scene"]),
            num_samples=len(tables["sample"]),
            num_annotations=len(annotations),
            dropped_annotations=len(tables["sample_annotation"]) - len(annotations),
            frame_interval=(gaps[len(gaps) // 2] * 1e-6) if gaps else 0.0,
        )
        os.replace(work, out_dir)  # fails if out_dir exists and is not empty
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return info


def _is_lyft_world(path: Path) -> bool:
    try:
        return json.loads((path / "synth_config.json").read_text()).get("format") == "lyft"
    except (OSError, ValueError):
        return False


def generate_lyft(
    out_dir: str | os.PathLike,
    preset: str = "mini",
    seed: int = 0,
    num_scenes: int | None = None,
    overwrite: bool = False,
    version: str | None = None,
    workers: int = 1,
    progress: bool = True,
    **options: Any,
) -> LyftWorldInfo:
    """The synthetic world (``cam4docc.synthetic.generate``, same preset / seed / options) at
    Lyft's 5 Hz (``key_frame_interval`` = 0.2 s unless given), in the Lyft layout under
    ``out_dir``, tables in ``out_dir/<version>`` (default ``v1.01-train``). Also writes
    ``synth_config.json`` and ``synth_result.json`` (counts, timings) there."""
    from cam4docc.synthetic import generate

    started = time.perf_counter()
    out_dir = Path(out_dir)
    version = version or LYFT_VERSION
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"{out_dir}: exists and is not a directory")
    if out_dir.exists() and any(out_dir.iterdir()):
        if not overwrite:
            raise FileExistsError(
                f"{out_dir}: directory is not empty (pass --overwrite to replace a synthetic world there)"
            )
        if not _is_lyft_world(out_dir):  # never delete a folder we did not write
            raise FileExistsError(f"{out_dir}: not empty and not a Lyft-format synthetic world; will not overwrite it")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    options.setdefault("key_frame_interval", LYFT_FRAME_INTERVAL)
    with tempfile.TemporaryDirectory(prefix=f".{out_dir.name}.nuscenes.", dir=out_dir.parent) as scratch:
        synth = generate(Path(scratch) / "world", preset=preset, seed=seed, num_scenes=num_scenes,
                         workers=workers, progress=progress, **options)
        staged = Path(scratch) / "lyft"
        info = convert_to_lyft(synth.dataroot, synth.version, staged, version)
        nuscenes_result = json.loads((synth.dataroot / "synth_result.json").read_text())
        config = {"format": "lyft", "preset": preset, "seed": seed, "num_scenes": len(synth.scene_names),
                  "version": version, "options": dataclasses.asdict(synth.options)}
        atomic_write_json(staged / "synth_config.json", config)
        atomic_write_json(staged / "synth_result.json", {
            **info.to_json(), "dataroot": str(out_dir.resolve()), "scenes": info.num_scenes,
            "key_frames": info.num_samples, "seconds": round(time.perf_counter() - started, 3),
            "annotated_objects_per_key_frame": nuscenes_result.get("annotated_objects_per_key_frame")})
        if out_dir.exists():
            shutil.rmtree(out_dir)  # only reached with overwrite
        os.replace(staged, out_dir)
    return dataclasses.replace(info, dataroot=out_dir.resolve())
