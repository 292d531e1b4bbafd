"""Evaluate stored forecasts against a built root: the paper's tables in one pass.

``evaluate(data_root, pred_dir, EvalConfig(task=1, ...))`` reads every sequence of the built
root (one split or all), the prediction file of the same id (``cam4docc.io.write_prediction``),
and sums the metrics' counts (``cam4docc.metrics``); ``cam4docc.viz.tables`` prints the results
like the paper. ``evaluate(data_root, pred_dir, 1, vpq=True)`` builds the config from keywords.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from tqdm import tqdm

from cam4docc import io
from cam4docc.io.predictions import prediction_path
from cam4docc.metrics import NORMALISATIONS, MetricInputError, sequence_panoptic_counts, summarise
from cam4docc.metrics.counts import IOU_F_MODES, check_pair, occupancy_and_held_counts
from cam4docc.metrics.motion import summarise_motion
from cam4docc.metrics.occupancy import one_class_view, summarise_eight
from cam4docc.metrics.vpq import CONSISTENCY, summarise_vpq
from cam4docc.metrics.vpq_categories import panoptic_counts_per_category, summarise_vpq_categories
from cam4docc.tasks import CLASS_NAMES, GMO_CATEGORIES, IGNORE, TASKS, get_task, gmo_classes_of


class EvaluationError(ValueError):
    """Ground truth and predictions cannot be evaluated together; the message names the sequence."""


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Every option of one evaluation (``cam4docc eval``'s flags; recorded in the result's ``config``).

    - ``task``: 1-4 (``cam4docc.tasks``); ``split``: the built root's split to score, None = all.
    - ``vpq``: also 3D VPQ; ``iou_threshold``: a match is a TP above this IoU (0.2);
      ``vpq_normalisation`` / ``vpq_consistency``: ``metrics.vpq.NORMALISATIONS`` / ``CONSISTENCY``.
    - ``iou_f``: ``mean`` of the per-step IoUs (the paper's formula) or ``pooled`` (one confusion
      matrix over every future frame, the reference code's); docs/protocol.md.
    - ``allow_missing``: a sequence without a forecast counts as an all-free one.
    - ``workers``: processes scoring sequences (the summed counts, hence the result, are identical).
    """

    task: int
    split: str | None = None
    vpq: bool = False
    iou_threshold: float = 0.2
    vpq_normalisation: str = "mean"
    vpq_consistency: str = "gt"
    iou_f: str = "mean"
    allow_missing: bool = False
    workers: int = 1
    progress: bool = True

    def __post_init__(self) -> None:
        choices = {"task": tuple(TASKS), "vpq_normalisation": tuple(NORMALISATIONS),
                   "vpq_consistency": CONSISTENCY, "iou_f": IOU_F_MODES}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise EvaluationError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if int(self.workers) < 1:
            raise EvaluationError(f"workers must be >= 1, got {self.workers!r}")
        if not 0 <= self.iou_threshold < 1:
            raise EvaluationError(f"the VPQ IoU threshold must be in [0, 1), got {self.iou_threshold!r}")


def empty_prediction(shape: tuple[int, int, int], num_frames: int, with_instances: bool) -> io.SparseFrames:
    """An all-free forecast of ``num_frames`` frames over a grid of ``shape`` (X, Y, Z)."""
    values = {"label": np.zeros(0, np.uint8)}
    if with_instances:
        values["instance"] = np.zeros(0, np.int32)
    return io.SparseFrames.from_frames(shape, [(np.zeros(0, np.int64), values) for _ in range(num_frames)])


def _select(frames: io.SparseFrames, name: str, keep) -> io.SparseFrames:
    """The voxels of every frame whose payload ``name`` passes ``keep``, with that payload only."""
    mask = keep(frames.values[name])
    if mask.all():  # (every predicted voxel of task 1 has an instance: no copy)
        return io.SparseFrames(frames.shape, frames.offsets, frames.index, {name: frames.values[name]})
    kept = [np.count_nonzero(mask[lo:hi]) for lo, hi in zip(frames.offsets[:-1], frames.offsets[1:])]
    offsets = np.cumsum([0] + kept, dtype=np.int64)  # (a running sum over every voxel is slower)
    return io.SparseFrames(frames.shape, offsets, frames.index[mask], {name: frames.values[name][mask]})


def instances_of(pred: io.SparseFrames) -> io.SparseFrames:
    """The predicted voxels that carry an instance id (> 0), payload ``instance``."""
    return _select(pred, "instance", lambda ids: ids > 0)


def ignored_voxels(labels: io.SparseFrames) -> io.SparseFrames:
    """The voxels the ground truth labels IGNORE (255), payload ``label``."""
    return _select(labels, "label", lambda label: label == IGNORE)


@dataclasses.dataclass(frozen=True)
class SequenceCounts:
    """What one sequence adds: occupancy counts ``3 x C x T`` (intersection, predicted, gt), the
    same for its forecast's t = 0 frame held still (``metrics.motion``), VPQ counts ``4 x T``;
    for forecasts of eight GMO classes, ``union`` / ``union_held``: the same two of the
    categories joined (one-class GMO, ``metrics.occupancy.one_class_view``), and
    ``vpq_categories``: VPQ counts ``8 x 4 x T`` per category (``metrics.vpq_categories``)."""

    sequence_id: str
    iou: np.ndarray
    held: np.ndarray
    vpq: np.ndarray | None
    missing: bool
    union: np.ndarray | None = None
    union_held: np.ndarray | None = None
    vpq_categories: np.ndarray | None = None


def _read_forecast(pred_dir: str, sequence_id: str, like, config: EvalConfig, gmo_classes: str = "one"):
    """(forecast SparseFrames, whether it was missing and taken as empty)."""
    path = prediction_path(pred_dir, sequence_id)
    if path.is_file():
        unordered = isinstance(like, io.sparse.UnorderedFrames)  # (counted by a kernel that takes int32 indices)
        try:  # (the ground truth's grid and frames bound what is read of the forecast)
            return io.read_sparse_prediction(pred_dir, sequence_id, ("instance",) if config.vpq else (),
                                             np.int32 if unordered and np.prod(like.shape) < 1 << 31 else np.int64,
                                             writable=False,  # (only counted: read-only is enough)
                                             grid_shape=like.shape, num_frames=like.num_frames,
                                             gmo_classes=gmo_classes), False
        except io.LabelFormatError as error:
            raise EvaluationError(f"sequence {sequence_id!r}: {error}") from error
    if not config.allow_missing:
        raise EvaluationError(
            f"sequence {sequence_id!r}: no prediction {path} "
            "(use --allow-missing to count missing sequences as empty forecasts)"
        )
    return empty_prediction(like.shape, like.num_frames, with_instances=config.vpq), True


def score_sequence(data_root: str, pred_dir: str, sequence_id: str, config: EvalConfig,
                   index: io.DatasetIndex | None = None) -> SequenceCounts:
    """The counts of one sequence; errors name the sequence (and its prediction file). ``index``:
    the root's, when the caller has read it already."""
    return score_sequence_methods(data_root, [pred_dir], sequence_id, config, index)[0]


def score_sequence_methods(data_root: str, pred_dirs: list[str], sequence_id: str, config: EvalConfig,
                           index: io.DatasetIndex | None = None,
                           modes: list[str] | None = None) -> list[SequenceCounts]:
    """``score_sequence`` of the forecasts in each of ``pred_dirs``, the ground truth read and
    decoded once for all of them (for a fine task, most of a sequence's cost). Tasks 2 and 4
    without VPQ read only the fine labels, in no voxel order (``io.labels.read_fine_task_labels``:
    no GMO boxes, instance ids or sort), and count them as they come; the counts are the same.
    ``modes``: each folder's ``gmo_classes`` (``forecast_gmo_classes``; None: read here); the
    ground truth is read with eight classes when one folder has them, and joined for the others."""
    index = index or io.read_index(data_root)
    modes = modes or [forecast_gmo_classes(pred_dir, index) for pred_dir in pred_dirs]
    mode = "eight" if "eight" in modes else "one"
    if config.task in io.labels.UNORDERED_TASKS and not config.vpq:
        shared = {"gt": io.labels.read_fine_task_labels(data_root, sequence_id, config.task, index, gmo_classes=mode)}
    else:
        labels = io.SequenceLabels(data_root, sequence_id, index)
        shared = {"gt": labels.sparse_labels(config.task, mode)}
        if config.vpq:
            shared["instances"], shared["ignored"] = labels.sparse_instances(config.task), ignored_voxels(shared["gt"])
    shared["num_frames"] = index.num_future + 1
    shared["mode"] = mode
    return [_score_forecast(shared, str(pred_dir), sequence_id, config, folder_mode)
            for pred_dir, folder_mode in zip(pred_dirs, modes)]


def _score_forecast(shared: dict[str, Any], pred_dir: str, sequence_id: str, config: EvalConfig,
                    gmo_classes: str = "one") -> SequenceCounts:
    """The counts of one forecast against ``shared`` ground truth (``score_sequence_methods``),
    its labels of ``gmo_classes``."""
    gt = shared["gt"]
    if shared.get("mode", "one") != gmo_classes:  # a one-class forecast on eight-class labels: their union
        if "gt_one" not in shared:
            shared["gt_one"] = one_class_view(gt)
        gt = shared["gt_one"]
    pred, missing = _read_forecast(pred_dir, sequence_id, gt, config, gmo_classes)
    classes = get_task(config.task, gmo_classes).classes
    try:
        check_pair(gt, pred, shared["num_frames"])
        vpq_counts = vpq_categories = None
        if config.vpq:
            if "instance" not in pred.values:
                raise MetricInputError("the prediction has no instance ids (write_prediction(instances=...))")
            vpq_counts = sequence_panoptic_counts(
                shared["instances"], instances_of(pred), shared["ignored"], config.iou_threshold,
                config.vpq_consistency,
            )  # fmt: skip
            if gmo_classes == "eight":  # each instance in its category (gt: the eight-class labels)
                vpq_categories = panoptic_counts_per_category(
                    shared["instances"], gt, pred.select(pred.values["instance"] > 0, ("instance", "label")),
                    len(GMO_CATEGORIES), shared["ignored"], config.iou_threshold, config.vpq_consistency)
        iou, held = occupancy_and_held_counts(gt, pred, classes)  # (the held present: metrics.motion)
        union = union_held = None
        if gmo_classes == "eight":  # the categories joined: the one-class figures too
            union, union_held = occupancy_and_held_counts(one_class_view(gt), one_class_view(pred),
                                                          TASKS[config.task].classes)
        counts = SequenceCounts(sequence_id, iou, held, vpq_counts, missing, union, union_held, vpq_categories)
    except MetricInputError as error:
        path = prediction_path(pred_dir, sequence_id)
        raise EvaluationError(f"sequence {sequence_id!r} ({path}): {error}") from error
    return counts


def warm_up_kernels() -> None:
    """Load the compiled kernels the scoring uses (decoding, fine labels, counting) once, before
    the first sequence and before any worker is forked (``cam4docc.io.kernels``)."""
    from cam4docc.io import kernels as io_kernels
    from cam4docc.metrics import kernels as metric_kernels

    io_kernels.warm_up()
    metric_kernels.warm_up()


def _score_job(job: tuple[str, list[str], str, EvalConfig, io.DatasetIndex, list[str]]) -> list[SequenceCounts]:
    return score_sequence_methods(*job)


def _check_inputs(data_root, pred_dir, config: EvalConfig) -> tuple[io.DatasetIndex, list[str]]:
    """The root's index and the sequence ids to score; EvaluationError for what cannot work."""
    index = io.read_index(data_root)
    if TASKS[config.task].fine and not index.has_fine:
        raise EvaluationError(f"{data_root}: task {config.task} needs fine-grained labels; "
                              "this root was built without them")
    if not Path(pred_dir).is_dir():
        raise EvaluationError(f"prediction folder {pred_dir} does not exist")
    sequences = io.list_sequences(data_root, config.split)
    if not sequences:
        raise EvaluationError(f"{data_root}: no sequences{f' in split {config.split!r}' if config.split else ''}")
    io.predictions.check_one_writer(pred_dir, sequences)  # a folder mixed from two methods is not one forecast
    check_writer_fits(pred_dir, config.task, index.grid, forecast_gmo_classes(pred_dir, index))
    return index, sequences


def forecast_gmo_classes(pred_dir, index: io.DatasetIndex) -> str:
    """How the forecasts of ``pred_dir`` are scored: ``eight`` GMO classes when its
    ``writer.json`` says they are of the eight categories (``io.predictions.forecast_fields``)
    and the root was built with them; ``one`` otherwise (on an eight-class root, against its
    labels' union: the V1.1 figures). EvaluationError for eight-class forecasts on a one-class root."""
    writer = io.predictions.read_writer(pred_dir)
    if io.predictions.writer_gmo_classes(writer) == "one":
        return "one"
    if gmo_classes_of(index.options) != "eight":
        raise EvaluationError(f"{Path(pred_dir) / io.predictions.WRITER_FILE}: forecasts of the eight GMO classes; "
                              "the built root has one-class GMO labels (build it with build.gmo_classes=eight)")
    return "eight"


#: Which GMO labels each task scores: a forecast serves another task of the same GMO labels
#: whose classes it has (a task-3 forecast is scored as task 1, as the demo does; not the reverse).
GMO_LABELS = {1: "inflated", 2: "fine-grained", 3: "inflated", 4: "fine-grained"}


def check_writer_fits(pred_dir, task: int, grid, gmo_classes: str = "one") -> None:
    """EvaluationError naming both when ``PRED/writer.json`` says its forecasts are of a task, of
    classes or on a grid that cannot be scored as ``task`` on ``grid`` (a VoxelGrid). A
    ``writer.json`` without those fields (written before them, or by other code) is not checked
    here: the files' own grid and frame count are still checked (``metrics.counts.check_pair``)."""
    writer = io.predictions.read_writer(pred_dir) or {}
    path = Path(pred_dir) / io.predictions.WRITER_FILE
    asked = io.predictions.forecast_fields(task, grid, gmo_classes)
    stated = writer.get("task")
    if stated is not None and not serves(stated, task):
        served = [str(other) for other in TASKS if serves(stated, other)]
        advice = f"; score them with --task {' or '.join(served)}" if served else ""
        raise EvaluationError(f"{path}: forecasts of task {stated}{_classes(stated)}, not of task {task}"
                              f"{_classes(task)} as asked{advice}")
    if isinstance(writer.get("classes"), list) and not set(asked["classes"]) <= set(map(str, writer["classes"])):
        raise EvaluationError(f"{path}: forecasts of the classes {', '.join(map(str, writer['classes']))}, "
                              f"task {task} scores {', '.join(asked['classes'])}")
    if "grid" in writer and writer["grid"] != asked["grid"]:
        raise EvaluationError(f"{path}: forecasts on the grid {_grid_text(writer['grid'])}, the built root's is "
                              f"{_grid_text(asked['grid'])}")


def serves(forecast_task, task: int) -> bool:
    """Whether forecasts of ``forecast_task`` can be scored as ``task``: the same GMO labels
    (``GMO_LABELS``) and every class ``task`` scores."""
    return isinstance(forecast_task, int) and GMO_LABELS.get(forecast_task) == GMO_LABELS[task] \
        and set(TASKS[task].classes) <= set(TASKS[forecast_task].classes)


def _classes(task) -> str:
    """`` (its title: its classes)`` of a task id, nothing for an unknown one."""
    return f" ({TASKS[task].title}: {', '.join(CLASS_NAMES[c] for c in TASKS[task].classes)})" if task in TASKS else ""


def _grid_text(grid: Any) -> str:
    """A ``writer.json`` grid (``io.predictions.grid_fields``) in a few words."""
    if not isinstance(grid, dict):
        return repr(grid)
    return f"{grid.get('lower')} .. {grid.get('upper')} m at {grid.get('voxel_size')} m"


@contextlib.contextmanager
def _scored(data_root, pred_dirs: list[str], sequences: list[str], config: EvalConfig,
            index: io.DatasetIndex) -> Iterator[Iterator[list[SequenceCounts]]]:
    """Each sequence's counts (one per folder of ``pred_dirs``), in order: in this process or in
    ``config.workers`` processes."""
    modes = [forecast_gmo_classes(d, index) for d in pred_dirs]
    jobs = [(str(data_root), [str(d) for d in pred_dirs], sequence_id, config, index, modes)
            for sequence_id in sequences]
    if config.workers == 1:
        yield map(_score_job, jobs)
        return
    with ProcessPoolExecutor(max_workers=int(config.workers)) as pool:
        yield pool.map(_score_job, jobs, chunksize=max(1, min(16, len(jobs) // (4 * int(config.workers)))))


def _result(index: io.DatasetIndex, totals: dict[str, np.ndarray], missing: list[str], config: EvalConfig,
            paths: dict[str, str], gmo_classes: str = "one") -> dict[str, Any]:
    """The result dictionary (percent) from the summed counts (``gmo_classes="eight"``: per
    category, with the union as ``GMO`` and ``one_class``: ``metrics.occupancy.summarise_eight``)."""
    classes = get_task(config.task, gmo_classes).classes
    if gmo_classes == "eight":
        result = {"task": config.task, **summarise_eight(classes, totals["iou"], totals["union"], iou_f=config.iou_f)}
        result.update(summarise_motion(classes, totals["iou"], totals["held"], "eight",
                                       (totals["union"], totals["union_held"])))
    else:
        result = {"task": config.task, **summarise(classes, *totals["iou"], iou_f=config.iou_f)}
        result.update(summarise_motion(classes, totals["iou"], totals["held"]))  # held_IoU_f, motion_gain
    result["sequences"] = int(totals["sequences"])
    result["horizons_s"] = [round(index.frame_interval * t, 6) for t in range(1, index.num_future + 1)]
    result["missing"] = len(missing)
    result["missing_ids"] = missing
    result["dataset"] = {"source": index.source, "version": index.version, "split": config.split}
    result["config"] = {**paths, **dataclasses.asdict(config)}
    del result["config"]["progress"]
    if config.vpq:
        result.update(summarise_vpq(totals["vpq"], config.iou_threshold, config.vpq_normalisation,
                                    config.vpq_consistency))
        if gmo_classes == "eight":
            result.update(summarise_vpq_categories(totals["vpq_categories"], list(GMO_CATEGORIES),
                                                   config.vpq_normalisation))
    return result


def _as_config(config: EvalConfig | int, options: dict[str, Any]) -> EvalConfig:
    if not isinstance(config, EvalConfig):
        return EvalConfig(task=config, **options)
    return dataclasses.replace(config, **options) if options else config


def evaluate(data_root: str | os.PathLike, pred_dir: str | os.PathLike, config: EvalConfig | int,
             **options: Any) -> dict[str, Any]:
    """Score the forecasts in ``pred_dir`` against the built root ``data_root``.

    ``config``: an ``EvalConfig``, or a task id with ``EvalConfig``'s other fields as keywords.
    Every sequence of ``config.split`` must have ``PRED/<id>.npz`` of the same grid and Nf + 1
    frames (or counts as empty with ``allow_missing``, listed in ``missing_ids``). Returns
    percentages: ``task``, ``IoU_c``, ``IoU_f`` (as ``config.iou_f`` says), ``wIoU_f``,
    ``IoU_per_step`` (each {"GMO"/"GSO"/"mean": value, None = undefined}), ``IoU_f_mode``,
    ``horizons_s`` (seconds of the per-step entries), ``held_IoU_f`` and ``motion_gain``
    (``cam4docc.metrics.motion``), ``sequences``, ``missing``, ``undefined``, ``counts``,
    ``dataset``, ``config``; and ``VPQ``, ``VPQ_per_step``, ``VPQ_counts``, ``VPQ_options`` when
    ``config.vpq``, with ``VPQ_per_category`` and ``VPQ_per_category_step`` for forecasts of the
    eight GMO classes (``metrics.vpq_categories``; ``VPQ`` is then the categories' union's).
    """
    return _evaluate_folders(data_root, [pred_dir], _as_config(config, options))[0]


def _evaluate_folders(data_root: str | os.PathLike, pred_dirs: list, config: EvalConfig) -> list[dict[str, Any]]:
    """``evaluate`` of each folder of ``pred_dirs``, in one pass over the sequences."""
    for pred_dir in pred_dirs:
        index, sequences = _check_inputs(data_root, pred_dir, config)
    modes = [forecast_gmo_classes(pred_dir, index) for pred_dir in pred_dirs]
    warm_up_kernels()
    steps, num_union = index.num_future + 1, len(TASKS[config.task].classes)
    totals = [{"iou": np.zeros((3, len(get_task(config.task, mode).classes), steps), np.int64),
               "held": np.zeros((3, len(get_task(config.task, mode).classes), steps), np.int64),
               "union": np.zeros((3, num_union, steps), np.int64),
               "union_held": np.zeros((3, num_union, steps), np.int64),
               "vpq": np.zeros((4, steps)), "vpq_categories": np.zeros((len(GMO_CATEGORIES), 4, steps)),
               "sequences": 0, "missing": []} for mode in modes]
    with tqdm(total=len(sequences), desc=f"eval task {config.task}", unit="seq", disable=not config.progress) as bar, \
            _scored(data_root, pred_dirs, sequences, config, index) as scored:
        for per_folder in scored:
            for total, counts in zip(totals, per_folder):
                total["iou"] += counts.iou
                total["held"] += counts.held
                if counts.union is not None:
                    total["union"] += counts.union
                    total["union_held"] += counts.union_held
                if counts.vpq is not None:
                    total["vpq"] += counts.vpq
                if counts.vpq_categories is not None:
                    total["vpq_categories"] += counts.vpq_categories
                if counts.missing:
                    total["missing"].append(counts.sequence_id)
                total["sequences"] += 1
            bar.update()
    return [_result(index, total, total.pop("missing"), config, {"data": str(data_root), "pred": str(pred_dir)}, mode)
            for total, pred_dir, mode in zip(totals, pred_dirs, modes)]


def evaluate_methods(data_root: str | os.PathLike, predictions: dict[str, str | os.PathLike],
                     config: EvalConfig | int, **options: Any) -> dict[str, dict[str, Any]]:
    """``evaluate`` of several methods' forecasts over the same built root: ``predictions``
    maps a method name (a table row, e.g. "PowerBEV-3D", "OCFNet*") to its prediction folder.
    Returns {name: result}, in the given order. Each sequence's ground truth is read and decoded
    once for all the methods."""
    if not predictions:
        raise EvaluationError("no prediction folders to evaluate")
    results = _evaluate_folders(data_root, list(predictions.values()), _as_config(config, options))
    return dict(zip(predictions, results))
