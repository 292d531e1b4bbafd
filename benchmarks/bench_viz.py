"""Time ``cam4docc viz`` on one full-size (512 x 512 x 40) sequence of a made-up street.

The scene: a ground plane, building blocks on both sides, 24 parked cars, 10 moving cars and
8 walking pedestrians (constant velocity), six 1600 x 900 camera JPEGs per key frame. Prints
the seconds to render the figure, BEV PNGs and GIF, ground truth and a forecast beside it.

    python benchmarks/bench_viz.py [--json FILE] [--keep DIR]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from cam4docc import io
from cam4docc.geometry import VoxelGrid, make_transform, yaw_to_matrix
from cam4docc.io.sparse import SparseFrames
from cam4docc.viz import VizConfig, render_sequence

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import make_parser, report  # noqa: E402

NP, NF = 2, 4
SEQUENCE = "scene-street_0000"
CHANNELS = [("CAM_FRONT_LEFT", 0.94), ("CAM_FRONT", 0.0), ("CAM_FRONT_RIGHT", -0.94),
            ("CAM_BACK_LEFT", 1.92), ("CAM_BACK", np.pi), ("CAM_BACK_RIGHT", -1.92)]


def make_street(root: Path, seed: int = 0) -> None:
    """Write a built root of one sequence on the full Cam4DOcc grid (y forward, like LIDAR_TOP)."""
    rng = np.random.default_rng(seed)
    grid = VoxelGrid()
    nx, ny, nz = grid.shape
    io.write_index(root, io.DatasetIndex(grid=grid, num_past=NP, num_future=NF, source="bench", version="street",
                                         dataroot="data", has_fine=True, frame_interval=0.5))
    ground_z = 16  # z = -1.8 m: the road under a LIDAR_TOP mounted 1.8 m high
    xs, ys = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    road = np.abs(xs - nx // 2) < 60  # a 24 m wide road along y
    ground = grid.flatten(np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, ground_z)], -1))
    ground_cls = np.where(road.ravel(), 11, 13)
    blocks = []
    for side in (-1, 1):
        for y0 in range(0, ny, 90):
            x0 = nx // 2 + side * (80 + rng.integers(0, 20))
            width, depth, height = rng.integers(30, 60), rng.integers(50, 80), rng.integers(10, nz - ground_z)
            bx = np.arange(min(x0, x0 + side * width), max(x0, x0 + side * width))
            by = np.arange(y0, min(y0 + depth, ny))
            bz = np.arange(ground_z + 1, ground_z + 1 + height)
            idx = np.stack(np.meshgrid(bx.clip(0, nx - 1), by, bz, indexing="ij"), -1).reshape(-1, 3)
            blocks.append(grid.flatten(idx))
    static = np.concatenate([ground] + blocks)
    static_cls = np.concatenate([ground_cls] + [np.full(len(b), 15) for b in blocks]).astype(np.uint8)
    static, first = np.unique(static, return_index=True)
    static_cls = static_cls[first]

    agents = []  # (centre at t=0, velocity m/frame, yaw, size)
    for side in (-9.0, 9.0):  # parked cars in 7 m slots on both kerbs (boxes never overlap)
        for y in rng.choice(np.arange(-45.0, 46.0, 7.0), 12, replace=False):
            agents.append((np.array([side, y, -0.95]), np.zeros(3), np.pi / 2, (1.9, 4.5, 1.7)))
    for lane in (-5.5, -2.0, 2.0, 5.5):  # each lane moves at one speed, cars 25 m apart
        speed = rng.uniform(2.0, 6.0) * (1 if lane < 0 else -1)
        for y in np.arange(-40.0, 40.0, 25.0)[: 2 + int(abs(lane) > 3)] + rng.uniform(0, 8):
            agents.append((np.array([lane, y, -0.95]), np.array([0, speed, 0]), np.pi / 2, (1.9, 4.6, 1.6)))
    for _ in range(8):
        heading = rng.uniform(-np.pi, np.pi)
        agents.append((np.array([rng.choice([-14.0, 14.0]), rng.uniform(-40, 40), -1.0]),
                       np.array([np.cos(heading), np.sin(heading), 0]) * 0.7, heading, (0.7, 0.7, 1.7)))
    centres = np.full((NP + NF + 1, len(agents) + 1, 3), np.nan, np.float32)
    gmo_frames, fine_frames = [], []
    for t in range(-NP, NF + 1):
        index, instance = [], []
        for k, (centre, velocity, yaw, size) in enumerate(agents, start=1):
            position = centre + velocity * t
            centres[NP + t, k] = position
            if t < 0:
                continue
            voxels = grid.voxels_in_box(position, size, yaw_to_matrix(yaw))
            index.append(voxels)
            instance.append(np.full(len(voxels), k, np.uint16))
        if t < 0:
            continue
        index, keep = np.unique(np.concatenate(index), return_index=True)
        instance = np.concatenate(instance)[keep]
        gmo_frames.append((index, {"instance": instance}))
        free_static = ~np.isin(static, index, assume_unique=True)
        fine_frames.append((np.concatenate([index, static[free_static]]),
                            {"cls": np.concatenate([np.full(len(index), 4, np.uint8), static_cls[free_static]]),
                             "instance": np.concatenate([instance, np.zeros(free_static.sum(), np.uint16)])}))
    frames = []
    for t in range(-NP, NF + 1):
        cameras = []
        for channel, yaw in CHANNELS:
            path = f"samples/{channel}/{t + NP}.jpg"
            (root / "data" / "samples" / channel).mkdir(parents=True, exist_ok=True)
            sky = np.linspace(200, 90, 450)[:, None, None] * np.array([0.8, 0.9, 1.0])
            road_px = np.linspace(90, 140, 450)[:, None, None] * np.ones(3)
            image = np.concatenate([np.broadcast_to(sky, (450, 1600, 3)), np.broadcast_to(road_px, (450, 1600, 3))])
            image = (image + rng.normal(0, 8, image.shape)).clip(0, 255).astype(np.uint8)
            Image.fromarray(image).save(root / "data" / path, quality=80)
            # camera z (optical axis) along the BEV direction yaw, measured from +y (forward)
            rotation = yaw_to_matrix(np.pi / 2 + yaw) @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
            cameras.append(io.CameraMeta(channel, path, 1600, 900, [[1266, 0, 800], [0, 1266, 450], [0, 0, 1]],
                                         make_transform(rotation, [0, 0, 0]).tolist()))
        frames.append(
            io.FrameMeta(t, f"s{t}", t * 500000, f"l{t}", "x", np.eye(4).tolist(), np.eye(4).tolist(), cameras)
        )
    instances = [io.InstanceMeta(k, f"i{k}", "vehicle.car", "car", -NP, NF) for k in range(1, len(agents) + 1)]
    meta = io.SequenceMeta(SEQUENCE, "val", "tok", "scene-street", frames, instances)
    io.write_sequence(root, meta, SparseFrames.from_frames(grid.shape, gmo_frames), centres,
                      SparseFrames.from_frames(grid.shape, fine_frames))


def make_forecast(root: Path, pred_dir: Path, task: int) -> None:
    """A forecast: the ground truth with every object lagging a frame (static-world-like) and no flow."""
    labels = io.read_labels(root, SEQUENCE, task)
    labels[labels == io.IGNORE] = io.FREE
    lagged = np.concatenate([labels[:1], labels[:-1]])
    io.write_prediction(pred_dir, SEQUENCE, lagged)


def street_and_forecast(base: Path, task: int) -> tuple[Path, Path]:
    """The street under ``base/built`` and its lagged task-``task`` forecast under ``base/pred``."""
    root, pred = base / "built", base / "pred"
    make_street(root)
    make_forecast(root, pred, task)
    return root, pred


def main(argv: list[str] | None = None) -> int:
    parser = make_parser(__doc__)
    parser.add_argument("--keep", help="write the scene and pictures here instead of a temporary folder")
    parser.add_argument("--task", type=int, default=3)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.keep or tmp)
        root, pred = street_and_forecast(base, args.task)
        out = base / "viz"
        start = time.perf_counter()
        render_sequence(root, SEQUENCE, out, pred_dir=pred, config=VizConfig(task=args.task, gif=True))
        seconds = time.perf_counter() - start
    report(
        "viz_seconds_per_sequence",
        round(seconds, 2),
        "s",
        {"grid": "512 x 512 x 40", "task": args.task, "outputs": "figure PNG, 2 BEV PNGs, GIF of 5 frames"},
        args.json,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
