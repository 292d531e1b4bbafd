"""Evaluation speed on full-size grids: milliseconds per sequence for each task and for VPQ.

A synthetic sequence on the Cam4DOcc grid (512 x 512 x 40, Nf = 4 -> 5 frames) with ~40 GMO
boxes per frame (inflated labels with instance ids) and ~300k fine-grained voxels per frame
(GSO, fine GMO inside the boxes, a few percent ignored); the forecast shifts every box by a
voxel or two per step and perturbs a fifth of the fine voxels. Timed:

- ``metric``: ``OccupancyIoU.update`` per task and ``VPQ.update`` on in-memory SparseFrames;
- ``end-to-end``: ``cam4docc.engine.evaluate.evaluate`` over a written root (file decoding, the
  fine voxels moved from their key frames into the present frame, task label assembly and
  metrics), per sequence, in one process, and ``evaluate_methods`` of two task-4 folders in one
  pass (``two_methods``: both methods' time); and task 4 over a root of ``--scene-sequences``
  whose consecutive sequences share their key frames as a built root's do (``shared_key_frames``:
  each key frame read once for up to Nf + 1 sequences), in one process and with ``workers=2``
  (CPU time of both processes; ``workers2_speed_up_wall``: the wall-time ratio);
- ``read_task4_labels``: ``SequenceLabels(...).sparse_labels(4)`` from files alone, what a
  training sample of a fine task reads; ``read_task4_eval_labels``: what ``evaluate`` reads of
  them (``io.labels.read_fine_task_labels``: no boxes, instance ids or sort);
- ``kernel_load_once``: what a process pays once before its first sequence (importing numba and
  loading the compiled kernels from its cache, ``cam4docc.engine.evaluate.warm_up_kernels``),
  timed apart and before the end-to-end runs: a real eval spreads it over thousands of sequences.

The last line is the headline: the CPU time of the four tasks' IoU + task-1 VPQ for one sequence.
"""

from __future__ import annotations

import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import make_parser, report  # noqa: E402

from cam4docc import io  # noqa: E402
from cam4docc.engine.evaluate import EvalConfig, evaluate, evaluate_methods, warm_up_kernels  # noqa: E402
from cam4docc.geometry import VoxelGrid, make_transform, yaw_to_matrix  # noqa: E402
from cam4docc.io.fine import MOVABLE, FineFrame, FineLinks, clear_frame_cache, frame_path, write_frame  # noqa: E402
from cam4docc.io.labels import OCC_STATIC, read_fine_task_labels  # noqa: E402
from cam4docc.io.sparse import SparseFrames  # noqa: E402
from cam4docc.metrics import VPQ, OccupancyIoU  # noqa: E402
from cam4docc.tasks import TASKS  # noqa: E402

GRID = VoxelGrid()
NUM_FUTURE = 4


def _boxes(rng, count):
    centres = np.column_stack([rng.uniform(-45, 45, count), rng.uniform(-45, 45, count), rng.uniform(-1.5, 0, count)])
    sizes = np.column_stack([rng.uniform(1.8, 2.5, count), rng.uniform(4.0, 6.0, count), rng.uniform(1.5, 2.2, count)])
    yaws = rng.uniform(-np.pi, np.pi, count)
    velocity = rng.normal(0, 2.0, (count, 2))  # metres per step
    return centres, sizes, yaws, velocity


def _frame_boxes(boxes, t, shift=0.0):
    centres, sizes, yaws, velocity = boxes
    index, ids = [], []
    for k in range(len(centres)):
        centre = centres[k] + np.r_[velocity[k] * t + shift, 0.0]
        voxels = GRID.voxels_in_box(centre, sizes[k], yaw_to_matrix(yaws[k]))
        index.append(voxels)
        ids.append(np.full(len(voxels), k + 1, np.uint16))
    index, ids = np.concatenate(index), np.concatenate(ids)
    index, first = np.unique(index, return_index=True)  # overlapping boxes: keep one id
    return index, ids[first]


def make_sequence(rng, num_boxes=40, num_fine=300_000):
    """Ground truth (gmo, fine SparseFrames) and a forecast (dense-free SparseFrames per task)."""
    boxes = _boxes(rng, num_boxes)
    gmo_frames, fine_frames, pred_gmo_frames, pred_fine_frames = [], [], [], []
    for t in range(NUM_FUTURE + 1):
        gmo_index, gmo_ids = _frame_boxes(boxes, t)
        gmo_frames.append((gmo_index, {"instance": gmo_ids}))
        static = rng.choice(GRID.num_voxels, num_fine, replace=False)
        static = static[~np.isin(static, gmo_index)]
        fine_gmo = gmo_index[::3]  # the fine structure inside the boxes
        cls = rng.choice(np.array(OCC_STATIC + (0,), np.uint8), len(static), p=[0.97 / 8] * 8 + [0.03])
        cls[cls == 0] = 255
        fine_index = np.concatenate([static, fine_gmo])
        fine_cls = np.concatenate([cls, np.full(len(fine_gmo), 4, np.uint8)])
        fine_instance = np.concatenate([np.zeros(len(static), np.uint16), gmo_ids[::3]])
        fine_frames.append((fine_index, {"cls": fine_cls, "instance": fine_instance}))
        # forecast: boxes drift by up to 0.4 m per step, a fifth of the fine voxels replaced
        pred_index, pred_ids = _frame_boxes(boxes, t, shift=0.2 * t * rng.uniform(-1, 1))
        pred_gmo_frames.append((pred_index, pred_ids))
        keep = rng.random(len(static)) < 0.8
        noise = rng.choice(GRID.num_voxels, int((~keep).sum()), replace=False)
        pred_fine_frames.append(np.unique(np.concatenate([static[keep], noise])))
    gmo = SparseFrames.from_frames(GRID.shape, gmo_frames)
    fine = SparseFrames.from_frames(GRID.shape, fine_frames)
    return gmo, fine, pred_gmo_frames, pred_fine_frames


def prediction_for(task, pred_gmo_frames, pred_fine_frames) -> SparseFrames:
    """The forecast of one task: GMO boxes (tasks 1, 3) or their fine third (2, 4), GSO for 3, 4."""
    frames = []
    for (gmo_index, gmo_ids), static in zip(pred_gmo_frames, pred_fine_frames):
        if task in (2, 4):
            gmo_index, gmo_ids = gmo_index[::3], gmo_ids[::3]
        label = np.full(len(gmo_index), io.GMO, np.uint8)
        instance = gmo_ids.astype(np.int32)
        if task in (3, 4):
            static = static[~np.isin(static, gmo_index, assume_unique=True)]
            gmo_index = np.concatenate([gmo_index, static])
            label = np.concatenate([label, np.full(len(static), io.GSO, np.uint8)])
            instance = np.concatenate([instance, np.zeros(len(static), np.int32)])
        frames.append((gmo_index, {"label": label, "instance": instance}))
    return SparseFrames.from_frames(GRID.shape, frames)


class _Labels(io.SequenceLabels):
    """SequenceLabels over in-memory arrays (no file), to time the metrics alone."""

    def __init__(self, gmo, fine):  # noqa: D107 - deliberately skips the file read
        self.gmo, self.fine, self.sequence_id = gmo, fine, "bench"


def write_files(folder: Path, data, shared: bool = False) -> tuple[Path, dict[int, Path]]:
    """A built root and a prediction folder per task of the sequences: the fine voxels as key
    frames in their own LiDAR frames (the ego turns 2 degrees and drives 4 m per step), moved into
    the present frame when read, as in a built nuScenes root; the forecasts (task 1: inflated GMO
    with instance ids, task 4: fine GMO and GSO) through the package's writer. Each sequence has
    key frames of its own, or with ``shared`` one scene's: sequence k uses key frames k..k+Nf, as
    consecutive sequences of a built root do (a key frame is then read once for Nf + 1 of them)."""
    root, pred_dirs = folder / "gt", {task: folder / f"pred{task}" for task in (1, 4)}
    io.write_index(root, io.DatasetIndex(GRID, 2, NUM_FUTURE, "bench", "v", ".", True, 0.5))
    for k, (gmo, fine, pred_gmo, pred_fine) in enumerate(data):
        names, transforms, instances = [], [], []
        for t in range(fine.num_frames):
            key = k + t if shared else t  # shared: key frame j is the first frame of sequence j (the last's after)
            owner = min(key, len(data) - 1) if shared else k
            index, values = data[owner][1].frame(key - owner if shared else t)
            names.append(f"scene_{key:04d}" if shared else f"scene{k}_{t:04d}")
            if not frame_path(root, "val", names[-1]).is_file():
                write_frame(frame_path(root, "val", names[-1]), FineFrame(GRID, index, values["cls"]))
            transforms.append(make_transform(yaw_to_matrix(np.radians(2.0 * t)), [4.0 * t, 0.3 * t, 0.0]))
            instances.append(values["instance"][MOVABLE[values["cls"]]])
        links = FineLinks(names, np.stack(transforms), instances)
        meta = io.SequenceMeta(f"seq{k}", "val", "tok", "scene", [], [])
        io.write_sequence(root, meta, gmo, np.zeros((NUM_FUTURE + 3, 41, 3), np.float32), links)
        for task, pred_dir in pred_dirs.items():
            io.write_sparse_prediction(pred_dir, f"seq{k}", prediction_for(task, pred_gmo, pred_fine))
    return root, pred_dirs


def _cold(function, *args):
    """``function(*args)`` with no key frame cached (each timed run reads the files as the first does)."""
    clear_frame_cache()
    return function(*args)


def _read_task4_labels(root: Path, sequence_id: str, for_eval: bool = False) -> None:
    """Read one sequence's task-4 labels with no key frame cached, as a training sample does
    (sorted, with instance ids) or, ``for_eval``, as ``evaluate`` does (unordered labels)."""
    clear_frame_cache()
    if for_eval:
        read_fine_task_labels(root, sequence_id, 4)
    else:
        io.SequenceLabels(root, sequence_id).sparse_labels(4)


def _cpu_seconds() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def time_call(function, repeats):
    """Median (wall ms, CPU ms) of ``repeats`` calls. CPU time is this process's and its finished
    workers': on a shared, loaded machine it is the fairer figure (wall time includes waiting for a core)."""
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), _cpu_seconds()
        function()
        wall.append(time.perf_counter() - start)
        cpu.append(_cpu_seconds() - start_cpu)
    return 1000 * float(np.median(wall)), 1000 * float(np.median(cpu))


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--sequences", type=int, default=3, help="synthetic sequences (each ~2 s to make)")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats per sequence or run (median)")
    parser.add_argument("--scene-sequences", type=int, default=24,
                        help="sequences of the root whose key frames are shared, as a scene's in a built root")
    args = parser.parse_args()
    figures: dict[str, float] = {}
    # the compiled kernels' one load per process (numba's import, their cached machine code), first and apart
    figures["kernel_load_once_wall_ms"], figures["kernel_load_once_cpu_ms"] = time_call(warm_up_kernels, 1)
    rng = np.random.default_rng(0)
    data = [make_sequence(rng) for _ in range(args.sequences)]
    voxels = {
        "gmo_voxels_per_frame": float(np.mean([len(g.index) / g.num_frames for g, *_ in data])),
        "fine_voxels_per_frame": float(np.mean([len(f.index) / f.num_frames for _, f, *_ in data])),
    }
    for task in (1, 2, 3, 4):
        times, vpq_times = [], []
        for gmo, fine, pred_gmo, pred_fine in data:
            labels = _Labels(gmo, fine)
            gt = labels.sparse_labels(task)
            pred = prediction_for(task, pred_gmo, pred_fine)
            times.append(time_call(lambda: OccupancyIoU(task, NUM_FUTURE).update(gt, pred), args.repeats))
            if TASKS[task].gmo_only:
                gt_instances = labels.sparse_instances(task)
                pred_instances = SparseFrames(
                    pred.shape, pred.offsets, pred.index, {"instance": pred.values["instance"]}
                )
                vpq_times.append(time_call(lambda: VPQ(NUM_FUTURE).update(gt_instances, pred_instances), args.repeats))
        for name, measured in ((f"task{task}_iou", times), (f"task{task}_vpq", vpq_times)):
            if measured:
                figures[f"{name}_wall_ms"], figures[f"{name}_cpu_ms"] = np.mean(measured, axis=0).tolist()
    # end-to-end over files, task 1 + VPQ and task 4, in one process and in two
    with tempfile.TemporaryDirectory() as tmp:
        root, pred_dirs = write_files(Path(tmp), data)
        for task, vpq, workers in ((1, True, 1), (4, False, 1)):
            config = EvalConfig(task=task, vpq=vpq, workers=workers, progress=False)
            wall, cpu = time_call(lambda: _cold(evaluate, root, pred_dirs[task], config), args.repeats)
            name = f"end_to_end_task{task}{'_vpq' if vpq else ''}{f'_workers{workers}' if workers > 1 else ''}"
            figures[f"{name}_wall_ms"], figures[f"{name}_cpu_ms"] = wall / len(data), cpu / len(data)
        # two methods' forecasts in one pass (the same folder twice): the ground truth is read once
        config = EvalConfig(task=4, progress=False)
        wall, cpu = time_call(lambda: _cold(evaluate_methods, root, {"a": pred_dirs[4], "b": pred_dirs[4]}, config),
                              args.repeats)
        figures["end_to_end_task4_two_methods_wall_ms"] = wall / len(data)
        figures["end_to_end_task4_two_methods_cpu_ms"] = cpu / len(data)
        for name, for_eval in (("read_task4_labels", False), ("read_task4_eval_labels", True)):
            reads = [time_call(lambda: _read_task4_labels(root, f"seq{k}", for_eval), args.repeats)
                     for k in range(len(data))]
            figures[f"{name}_wall_ms"], figures[f"{name}_cpu_ms"] = np.mean(reads, axis=0).tolist()
    with tempfile.TemporaryDirectory() as tmp:  # one scene's key frames, shared as in a built root
        scene = (data * args.scene_sequences)[:args.scene_sequences]  # (the synthetic sequences, cycled)
        root, pred_dirs = write_files(Path(tmp), scene, shared=True)
        for workers in (1, 2):  # (enough sequences for the workers' start to be spread thin, as in a real eval)
            config = EvalConfig(task=4, workers=workers, progress=False)
            wall, cpu = time_call(lambda: _cold(evaluate, root, pred_dirs[4], config), args.repeats)
            name = f"end_to_end_task4_shared_key_frames{f'_workers{workers}' if workers > 1 else ''}"
            figures[f"{name}_wall_ms"], figures[f"{name}_cpu_ms"] = wall / len(scene), cpu / len(scene)
    shared = "end_to_end_task4_shared_key_frames"
    figures["workers2_speed_up_wall"] = figures[f"{shared}_wall_ms"] / figures[f"{shared}_workers2_wall_ms"]
    headline = sum(figures[f"task{t}_iou_cpu_ms"] for t in (1, 2, 3, 4)) + figures["task1_vpq_cpu_ms"]
    rounded = {name: round(value, 1) for name, value in {**voxels, **figures}.items()}
    report("eval_four_tasks_plus_vpq_cpu", round(headline, 1), "ms/sequence", rounded, args.json)


if __name__ == "__main__":
    main()
