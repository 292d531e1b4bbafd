"""Evaluate stored forecasts against a built root: the paper's tables in one pass.

``evaluate(gt_root, pred_dir, task)`` reads every sequence of the built root (one split or
all), the prediction file of the same id (``cam4docc.io.write_prediction``), and feeds the
metric objects of ``cam4docc.metrics``; ``cam4docc.viz.tables`` prints the results like the paper.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from cam4docc import io
from cam4docc.tasks import IGNORE, TASKS
from cam4docc.io.predictions import prediction_path
from cam4docc.metrics import NORMALISATIONS, MetricInputError, occupancy_counts, sequence_panoptic_counts, summarise
from cam4docc.metrics.counts import check_pair
from cam4docc.metrics.motion import held_counts, summarise_motion
from cam4docc.metrics.vpq import CONSISTENCY, summarise_vpq

class EvaluationError(ValueError):
    """Ground truth and predictions cannot be evaluated together; the message names the sequence."""


def empty_prediction(shape: tuple[int, int, int], num_frames: int, with_instances: bool) -> io.SparseFrames:
    """An all-free forecast of ``num_frames`` frames over a grid of ``shape`` (X, Y, Z)."""
    values = {"label": np.zeros(0, np.uint8)}
    if with_instances:
        values["instance"] = np.zeros(0, np.int32)
    return io.SparseFrames.from_frames(shape, [(np.zeros(0, np.int64), values) for _ in range(num_frames)])


def instances_of(pred: io.SparseFrames) -> io.SparseFrames:
    """The predicted voxels that carry an instance id (> 0), payload ``instance``."""
    frames = []
    for t in range(pred.num_frames):
        index, values = pred.frame(t)
        keep = values["instance"] > 0
        frames.append((index[keep], {"instance": values["instance"][keep]}))
    return io.SparseFrames.from_frames(pred.shape, frames)


def ignored_voxels(labels: io.SparseFrames) -> io.SparseFrames:
    """The voxels the ground truth labels IGNORE (255), payload ``label``."""
    frames = []
    for t in range(labels.num_frames):
        index, values = labels.frame(t)
        keep = values["label"] == IGNORE
        frames.append((index[keep], {"label": values["label"][keep]}))
    return io.SparseFrames.from_frames(labels.shape, frames)


@dataclasses.dataclass(frozen=True)
class _Job:
    """What a worker needs to score one sequence (picklable)."""

    gt_root: str
    pred_dir: str
    sequence_id: str
    task: int
    num_frames: int
    vpq: bool
    allow_missing: bool
    iou_threshold: float
    vpq_consistency: str


def score_sequence(job: _Job) -> tuple[np.ndarray, np.ndarray | None, bool, np.ndarray]:
    """Counts of one sequence: (occupancy counts 3 x C x T, VPQ counts 4 x T or None,
    whether its forecast was missing, occupancy counts 3 x C x T of its own t = 0 frame held
    still: ``metrics.motion``). Errors name the sequence."""
    labels = io.SequenceLabels(job.gt_root, job.sequence_id)
    gt = labels.sparse_labels(job.task)
    path = prediction_path(job.pred_dir, job.sequence_id)
    missing = not path.is_file()
    if not missing:
        pred = io.read_sparse_prediction(job.pred_dir, job.sequence_id)
    elif job.allow_missing:
        pred = empty_prediction(gt.shape, gt.num_frames, with_instances=job.vpq)
    else:
        raise EvaluationError(
            f"sequence {job.sequence_id!r}: no prediction {path} "
            "(use --allow-missing to count missing sequences as empty forecasts)"
        )
    try:
        check_pair(gt, pred, job.num_frames)
        iou_counts = occupancy_counts(gt, pred, TASKS[job.task].classes)
        present_counts = held_counts(gt, pred, TASKS[job.task].classes)
        vpq_counts = None
        if job.vpq:
            if "instance" not in pred.values:
                raise MetricInputError("the prediction has no instance ids (write_prediction(instances=...))")
            vpq_counts = sequence_panoptic_counts(
                labels.sparse_instances(job.task), instances_of(pred), ignored_voxels(gt),
                job.iou_threshold, job.vpq_consistency,
            )  # fmt: skip
    except MetricInputError as error:
        raise EvaluationError(f"sequence {job.sequence_id!r} ({path}): {error}") from None
    return iou_counts, vpq_counts, missing, present_counts


def evaluate(
    gt_root: str | os.PathLike,
    pred_dir: str | os.PathLike,
    task: int,
    vpq: bool = False,
    split: str | None = None,
    allow_missing: bool = False,
    iou_threshold: float = 0.2,
    vpq_normalisation: str = "mean",
    vpq_consistency: str = "gt",
    progress: bool = True,
    workers: int = 1,
) -> dict[str, Any]:
    """Score the forecasts in ``pred_dir`` against the built root ``gt_root``.

    Every sequence of ``split`` (all splits when None) must have ``PRED/<id>.npz`` of the
    same grid and Nf + 1 frames; with ``allow_missing`` a missing one counts as an all-free
    forecast and is counted in ``missing``. ``workers`` > 1 scores sequences in that many
    processes (the pooled counts are summed, so the result is identical). Returns percentages:
    ``task``, ``IoU_c``, ``IoU_f``, ``wIoU_f``, ``IoU_per_step`` (each {"GMO"/"GSO"/"mean":
    value, None = undefined}), ``horizons_s`` (seconds of the per-step entries), ``sequences``,
    ``missing``, ``undefined``, ``counts``, ``config``; and ``VPQ`` (+ ``VPQ_per_step``,
    counts) if ``vpq``. The numbers are those of ``OccupancyIoU`` / ``VPQ`` over the sequences.
    ``held_IoU_f`` and ``motion_gain`` (per class) score the forecast's own t = 0 frame held
    still for t = 1..Nf (``cam4docc.metrics.motion``).
    """
    if task not in TASKS:
        raise EvaluationError(f"task must be one of {tuple(TASKS)}, got {task!r}")
    if vpq_normalisation not in NORMALISATIONS:
        raise EvaluationError(f"VPQ normalisation must be one of {tuple(NORMALISATIONS)}, got {vpq_normalisation!r}")
    if vpq_consistency not in CONSISTENCY:
        raise EvaluationError(f"VPQ consistency must be one of {CONSISTENCY}, got {vpq_consistency!r}")
    if int(workers) < 1:
        raise EvaluationError(f"workers must be >= 1, got {workers!r}")
    index = io.read_index(gt_root)
    if TASKS[task].fine and not index.has_fine:
        raise EvaluationError(f"{gt_root}: task {task} needs fine-grained labels; this root was built without them")
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise EvaluationError(f"prediction folder {pred_dir} does not exist")
    sequences = io.list_sequences(gt_root, split)
    if not sequences:
        raise EvaluationError(f"{gt_root}: no sequences{f' in split {split!r}' if split else ''}")
    steps = index.num_future + 1
    jobs = [
        _Job(str(gt_root), str(pred_dir), sequence_id, task, steps, vpq, allow_missing, iou_threshold, vpq_consistency)
        for sequence_id in sequences
    ]
    iou_total = np.zeros((3, len(TASKS[task].classes), steps), np.int64)
    vpq_total = np.zeros((4, steps))
    held_total = np.zeros_like(iou_total)
    missing: list[str] = []
    bar = tqdm(total=len(jobs), desc=f"eval task {task}", unit="seq", disable=not progress)
    with contextlib.ExitStack() as stack:
        if int(workers) > 1:
            pool = stack.enter_context(ProcessPoolExecutor(max_workers=int(workers)))
            results = pool.map(score_sequence, jobs, chunksize=max(1, min(16, len(jobs) // (4 * int(workers)))))
        else:
            results = map(score_sequence, jobs)
        for job, (iou_counts, vpq_counts, was_missing, present_counts) in zip(jobs, results):
            iou_total += iou_counts
            held_total += present_counts
            if vpq_counts is not None:
                vpq_total += vpq_counts
            if was_missing:
                missing.append(job.sequence_id)
            bar.update()
    bar.close()
    classes = TASKS[task].classes
    result = {"task": task, **summarise(classes, *iou_total), "sequences": len(sequences)}
    result.update(summarise_motion(classes, iou_total, held_total))  # held_IoU_f, motion_gain
    result["horizons_s"] = [round(index.frame_interval * t, 6) for t in range(1, index.num_future + 1)]
    result["missing"] = len(missing)
    result["missing_ids"] = missing
    result["dataset"] = {"source": index.source, "version": index.version, "split": split}
    result["config"] = {
        "gt": str(gt_root),
        "pred": str(pred_dir),
        "task": task,
        "split": split,
        "vpq": vpq,
        "allow_missing": allow_missing,
        "iou_threshold": iou_threshold,
        "vpq_normalisation": vpq_normalisation,
        "vpq_consistency": vpq_consistency,
        "workers": int(workers),
    }
    if vpq:
        result.update(summarise_vpq(vpq_total, iou_threshold, vpq_normalisation, vpq_consistency))
    return result


def evaluate_methods(gt_root: str | os.PathLike, predictions: dict[str, str | os.PathLike], task: int,
                     **options: Any) -> dict[str, dict[str, Any]]:
    """``evaluate`` of several methods' forecasts over the same built root: ``predictions``
    maps a method name (a table row, e.g. "PowerBEV-3D", "OCFNet*") to its prediction folder;
    ``options`` are ``evaluate``'s. Returns {name: result}, in the given order."""
    if not predictions:
        raise EvaluationError("no prediction folders to evaluate")
    return {name: evaluate(gt_root, folder, task, **options) for name, folder in predictions.items()}
