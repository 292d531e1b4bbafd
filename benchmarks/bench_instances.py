"""Time 3D instance prediction (centres + flow association) per sequence on the full grid.

A made-up street on the 512 x 512 x 40 grid, t = 0..4: 20 parked cars, 14 moving cars and
10 walking pedestrians (never overlapping), with their ground-truth GMO voxels and 3D backward
centripetal flow (optionally with Gaussian noise, ``--flow-noise`` voxels, or scaled by
``--flow-scale``, as a model's flow would be). Times

- the dense path, ``predict_instances`` on 1 x 5 x 512 x 512 x 40 probability and
  1 x 5 x 3 x 512 x 512 x 40 flow tensors (what a model gives; includes gathering the GMO
  voxels), the headline;
- the sparse path, ``track_flat`` on the GMO voxels' flat indices and flow in metres;

and checks that the ids recovered are the true ones (a bijection, constant over time). Wall
and CPU milliseconds are both reported: on a shared machine CPU time is the steadier figure
(use ``--threads 1`` there; oversubscribed torch threads spin).

    python benchmarks/bench_instances.py [--device cuda] [--threads 1] [--flow-noise 0.5] [--json FILE]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

from cam4docc.builder.voxelise import voxelise_boxes
from cam4docc.geometry import VoxelGrid, yaw_to_matrix
from cam4docc.instances import InstanceConfig, predict_instances, track_flat

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import make_parser, report  # noqa: E402

NUM_FUTURE = 4


def make_street(grid: VoxelGrid, seed: int = 0):
    """Per t = 0..Nf: (flat GMO indices, true ids, flow M x 3 metres) of a street scene."""
    rng = np.random.default_rng(seed)
    agents = []  # centre at t = 0 (m), velocity (m per key frame), yaw, size (w, l, h)
    for side in (-9.0, 9.0):
        for y in rng.choice(np.arange(-45.0, 46.0, 9.0), 10, replace=False):
            agents.append((np.array([side, y, -0.95]), np.zeros(3), np.pi / 2, (1.9, 4.5, 1.7)))
    for lane in (-5.5, -2.0, 2.0, 5.5):
        speed = rng.uniform(2.0, 6.0) * (1 if lane < 0 else -1)
        for y in np.arange(-40.0, 40.0, 22.0)[: 3 + int(abs(lane) > 3)] + rng.uniform(0, 6):
            agents.append((np.array([lane, y, -0.95]), np.array([0, speed, 0]), np.pi / 2, (1.9, 4.6, 1.6)))
    times = np.arange(-1, NUM_FUTURE + 1)[:, None, None]
    while len(agents) < 44:  # pedestrians on the pavements, never within 1.5 m of another agent
        heading = rng.uniform(-np.pi, np.pi)
        walker = (np.array([rng.choice([-14.0, 14.0]), rng.uniform(-40, 40), -1.0]),
                  np.array([np.cos(heading), np.sin(heading), 0]) * 0.7, heading, (0.7, 0.7, 1.7))
        others = np.stack([c for c, _, _, _ in agents]) + times * np.stack([v for _, v, _, _ in agents])
        path = walker[0] + times[:, 0] * walker[1]
        if np.linalg.norm(others - path[:, None], axis=-1).min() > 1.5:
            agents.append(walker)
    frames = []
    for t in range(NUM_FUTURE + 1):
        boxes = [(k, c + t * v, np.asarray(s), yaw_to_matrix(yaw)) for k, (c, v, yaw, s) in enumerate(agents, 1)]
        flat, ids = voxelise_boxes(grid, boxes)
        before = np.stack([c + (t - 1) * v for c, v, _, _ in agents])
        flow = before[ids.astype(np.int64) - 1] - grid.flat_to_centre(flat)
        frames.append((flat, ids.astype(np.int64), flow.astype(np.float32)))
    return frames


def ids_correct(frames, predicted_per_frame) -> bool:
    mapping = {}
    for (_, truth, _), predicted in zip(frames, predicted_per_frame):
        for a, b in zip(truth.tolist(), predicted.tolist()):
            if b == 0 or mapping.setdefault(a, b) != b:
                return False
    return len(set(mapping.values())) == len(mapping)


def timed(function, repeat: int, device: str) -> tuple[float, float, object]:
    """Median wall-clock and CPU (this process, all threads) milliseconds of ``function()`` over
    ``repeat`` runs after one warm-up; CPU time is the steadier figure on a shared machine."""
    result = function()
    wall, cpu = [], []
    for _ in range(repeat):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        start, start_cpu = time.perf_counter(), time.process_time()
        result = function()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        wall.append((time.perf_counter() - start) * 1e3)
        cpu.append((time.process_time() - start_cpu) * 1e3)
    return float(np.median(wall)), float(np.median(cpu)), result


def main(argv: list[str] | None = None) -> int:
    parser = make_parser(__doc__)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--flow-noise", type=float, default=0.0, help="Gaussian flow noise, voxels (std)")
    parser.add_argument("--flow-scale", type=float, default=1.0, help="flow multiplied by this (a shrunk flow)")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    grid, config = VoxelGrid(), InstanceConfig()
    frames = make_street(grid)
    rng = np.random.default_rng(1)
    flows = [
        args.flow_scale * f + rng.normal(scale=args.flow_noise * grid.voxel_size, size=f.shape).astype(np.float32)
        for _, _, f in frames
    ]
    flats = [f for f, _, _ in frames]

    sparse_ms, sparse_cpu_ms, sparse = timed(
        lambda: track_flat(flats, flows, grid, config=config, device=args.device), args.repeat, args.device
    )
    sparse_ok = ids_correct(frames, [sparse.frame(t)[1]["instance"] for t in range(sparse.num_frames)])

    probability = torch.zeros((1, NUM_FUTURE + 1, grid.num_voxels), device=args.device)
    flow = torch.zeros((1, NUM_FUTURE + 1, 3, grid.num_voxels), device=args.device)
    for t, (flat, flow_t) in enumerate(zip(flats, flows)):
        index = torch.as_tensor(flat, device=args.device)
        probability[0, t, index] = 1.0
        flow[0, t, :, index] = torch.as_tensor(flow_t.T / grid.voxel_size, device=args.device)
    probability = probability.reshape((1, NUM_FUTURE + 1) + grid.shape)
    flow = flow.reshape((1, NUM_FUTURE + 1, 3) + grid.shape)
    dense_ms, dense_cpu_ms, dense = timed(
        lambda: predict_instances(probability, flow, config), args.repeat, args.device
    )
    dense_flat = dense[0].reshape(NUM_FUTURE + 1, -1).cpu()
    dense_ok = ids_correct(frames, [dense_flat[t, torch.as_tensor(f)].numpy() for t, f in enumerate(flats)])

    result = {
        "instances_dense_ms_per_sequence": dense_ms,
        "instances_sparse_ms_per_sequence": sparse_ms,
        "instances_dense_cpu_ms_per_sequence": dense_cpu_ms,
        "instances_sparse_cpu_ms_per_sequence": sparse_cpu_ms,
        "ids_correct_dense": dense_ok,
        "ids_correct_sparse": sparse_ok,
        "gmo_voxels_per_frame": int(np.mean([len(f) for f in flats])),
        "instances": int(frames[0][1].max()),
        "grid": list(grid.shape),
        "frames": NUM_FUTURE + 1,
        "flow_noise_voxels": args.flow_noise,
        "flow_scale": args.flow_scale,
        "device": args.device,
        "torch_threads": torch.get_num_threads(),
    }
    report("instances_ms_per_sequence", round(dense_ms, 1), "ms", result, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
