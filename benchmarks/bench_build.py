"""Label-building speed and size on full-size grids (512 x 512 x 40, Np = 2, Nf = 4).

Two inputs:

- ``--dataroot D --version V [--occ-root O]``: a dataset on disk through the real nuScenes
  adapter, e.g. the synthetic world's ``full`` preset (``cam4docc synth``);
- default: in-memory scenes shaped like the synthetic ``full`` preset (40 key frames, 40 lane
  vehicles, 30 parked, 40 pedestrians, ego at ~8 m/s), with ``--fine`` also nuScenes-Occupancy
  files of ~250k voxels per frame (ground everywhere, boxes' shells, buildings).

Prints sequences/s and bytes per sequence (labels .npz + metadata .json); the last line is
the headline, ``build_task1_flow`` (inflated GMO + instance centres for flow), or
``build_fine`` with fine labels.
"""

from __future__ import annotations

import resource
import tempfile
import time
from pathlib import Path

import numpy as np
from common import make_parser, report

from cam4docc import geometry
from cam4docc.builder.config import BuildConfig
from cam4docc.builder.runner import run_build
from cam4docc.sources import SceneInfo
from cam4docc.sources.records import BoxRecord, KeyFrameRecord, SceneRecord

FRAMES = 40
KINDS = [
    ("vehicle.car", (1.95, 4.6, 1.7), 70),
    ("vehicle.truck", (2.5, 7.0, 3.0), 6),
    ("vehicle.bus.rigid", (2.9, 11.0, 3.4), 2),
    ("human.pedestrian.adult", (0.65, 0.7, 1.75), 40),
]


class MemorySource:
    """Deterministic synthetic scenes as records (the ``cam4docc.sources.Source`` contract)."""

    name, frame_interval = "nuscenes", 0.5

    def __init__(self, root: Path, num_scenes: int, fine: bool):
        self.dataroot, self.version, self.num_scenes = root, "bench", num_scenes
        self.has_occupancy = fine
        self.splits = {"train": [f"scene-{i:04d}" for i in range(num_scenes)]}
        (root / "lidar.bin").write_bytes(b"\0" * 20)
        self.occ_dir = root / "occ"
        self.occ_dir.mkdir(exist_ok=True)

    def scenes(self):
        return [SceneInfo(f"tok{i}", f"scene-{i:04d}", "train", FRAMES) for i in range(self.num_scenes)]

    def resolved_options(self) -> dict:
        return {}

    def scene(self, token: str) -> SceneRecord:
        index = int(token[3:])
        rng = np.random.default_rng(index)
        agents = []
        for category, size, count in KINDS:
            for _ in range(count):
                moving = rng.random() < (0.6 if category.startswith("vehicle") else 0.8)
                speed = rng.uniform(5, 12) if category.startswith("vehicle") else rng.uniform(0.8, 1.6)
                agents.append((category, np.asarray(size) * rng.uniform(0.9, 1.1, 3), rng.uniform(-10, 330),
                               rng.uniform(-40, 40), rng.uniform(-np.pi, np.pi), speed if moving else 0.0))
        frames = []
        for k in range(FRAMES):
            ego_x = 4.0 * k
            boxes = []
            for a, (category, size, x0, y0, yaw, speed) in enumerate(agents):
                centre = np.array([x0 + speed * 0.5 * k * np.cos(yaw), y0 + speed * 0.5 * k * np.sin(yaw), size[2] / 2])
                if np.hypot(centre[0] - ego_x, centre[1]) > 60 or rng.random() < 0.03:  # annotation range, gaps
                    continue
                boxes.append(BoxRecord(f"a{a}-{k}", f"inst{index}-{a}", category, int(rng.integers(1, 5)), centre, size,
                                       geometry.yaw_to_quaternion(yaw), 10))
            occupancy = None
            if self.has_occupancy:
                occupancy = str(self.occ_dir / f"{token}-{k}.npy")
                if not Path(occupancy).exists():
                    np.save(occupancy, _occupancy(rng, boxes, ego_x))
            frames.append(
                KeyFrameRecord(
                    f"s{index}-{k}",
                    k,
                    500_000 * k,
                    f"l{index}-{k}",
                    "lidar.bin",
                    geometry.make_transform(np.eye(3), [ego_x, 0.0, 0.0]),
                    np.eye(4),
                    (),
                    tuple(boxes),
                    occupancy,
                )
            )
        return SceneRecord(token, f"scene-{index:04d}", "train", tuple(frames))


def _occupancy(rng, boxes, ego_x) -> np.ndarray:
    """~250k voxels [z, y, x, cls] in the LiDAR frame (= ego frame here)."""
    grid = geometry.VoxelGrid()
    xy = np.stack(np.meshgrid(np.arange(512), np.arange(512), indexing="ij"), -1).reshape(-1, 2)
    ground = np.column_stack([xy, np.full(len(xy), 24)])  # z = -0.1 m
    ground_cls = np.where(np.abs(xy[:, 1] - 256) < 40, 11, rng.choice([13, 14], len(xy)))
    keep = rng.random(len(xy)) < 0.85
    parts, classes = [ground[keep]], [ground_cls[keep]]
    for box in boxes:
        centre = box.translation - [ego_x, 0, 0]
        cells = grid.voxels_in_box(centre, box.size, geometry.quaternion_to_matrix(box.rotation))
        cells = cells[rng.random(len(cells)) < 0.3]
        parts.append(grid.unflatten(cells))
        classes.append(np.full(len(cells), 7 if "pedestrian" in box.category else 4))
    building = rng.integers([0, 0, 25], [512, 60, 40], (20000, 3))
    parts.append(building)
    classes.append(np.full(len(building), 15))
    index = np.concatenate(parts)
    return np.column_stack([index[:, ::-1], np.concatenate(classes)]).astype(np.int64)


def _cpu_seconds() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--dataroot"), parser.add_argument("--version"), parser.add_argument("--occ-root")
    parser.add_argument("--scenes", type=int, default=2, help="in-memory scenes (34 sequences each)")
    parser.add_argument("--fine", action="store_true", help="in-memory: also nuScenes-Occupancy fine labels")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "data").mkdir()
        if args.dataroot:
            from cam4docc.sources.nuscenes import NuScenesSource

            source = NuScenesSource(args.dataroot, args.version, args.occ_root)
        else:
            source = MemorySource(tmp / "data", args.scenes, args.fine)
            if args.fine:  # occupancy files are input, not build time: write them first
                for info in source.scenes():
                    source.scene(info.token)
        start, cpu_start = time.perf_counter(), _cpu_seconds()
        summary = run_build(source, tmp / "out", BuildConfig(), workers=args.workers, progress=False)
        seconds, cpu = time.perf_counter() - start, _cpu_seconds() - cpu_start
        written = summary["sequences_written"]
        result = {
            "sequences": written,
            "workers": args.workers,
            "with_fine": summary["with_fine"],
            "seconds": round(seconds, 3),
            "sequences_per_second": round(written / seconds, 3),
            # CPU time (this process + its finished workers): on a shared machine, wall time
            # understates the speed; workers / cpu_per_sequence is the rate on idle cores.
            "cpu_ms_per_sequence": round(1000 * cpu / max(written, 1), 1),
            "sequences_per_second_on_idle_cores": round(args.workers * written / cpu, 1) if cpu > 0 else None,
            "bytes_per_sequence": round(summary["bytes_written"] / max(written, 1)),
            "instances_per_sequence": round(summary["instances"] / max(written, 1), 1),
            "gmo_voxels_per_sequence": round(summary["voxels"].get("gmo_inflated", 0) / max(written, 1)),
        }
    name = "build_fine" if result["with_fine"] else "build_task1_flow"
    report(name, result["sequences_per_second"], "sequences/s", result, args.json)

if __name__ == "__main__":
    main()
