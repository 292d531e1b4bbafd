"""Reference forecasters with no learning: upper bounds for camera methods, and a cross-check
of the evaluation (``cam4docc predict --reference static-oracle|constant-velocity|coarse-oracle``).

- ``static-oracle``: the ground-truth present (t = 0) copied to every future step; each
  instance stays where it is.
- ``constant-velocity``: the ground-truth present at t = 0; for t >= 1 every instance present
  at t = 0 moves on at its last velocity (box centre at t = 0 minus at t = -1, per key frame;
  zero for an instance first seen at t = 0), heading and size held. Inflated GMO (tasks 1, 3)
  is voxelised from the moved box exactly like the labels (``build.voxelise.voxelise_boxes``,
  the root's ``box_mode``), which needs the present-frame boxes in the metadata
  (``InstanceMeta.boxes``); without them, and for fine-grained GMO (tasks 2, 4), the instance's
  t = 0 voxels are shifted by the motion rounded to whole voxels.

- ``coarse-oracle``: the ceiling of a model's grid. The ground truth of every frame t = 0..Nf,
  pooled into the model's voxels (``model.voxel_factor``) by the training block rule
  (``data.block_rule``, ``cam4docc.data.targets``), its block-mean flow, and both upsampled to
  the full grid exactly as a model's forecast is (``engine.predict.forecast_to_sparse``: the
  one-hot block classes trilinearly, then argmax; 3D instances tracked from the flow). A model
  on that grid that forecast its training targets perfectly would score this. Blocks the rule
  labels IGNORE are forecast free. It needs the experiment preset (``--config``) of the grid.

GSO (tasks 3, 4) of the first two is the present GSO copied to every step; moving GMO voxels win where they
overlap it. Voxels the ground truth ignores at t = 0 are left free. Both forecasters write
instance ids and the 3D backward centripetal flow (metres) of what they forecast.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from cam4docc import io
from cam4docc.builder.voxelise import voxelise_boxes
from cam4docc.geometry import VoxelGrid, quaternion_to_matrix
from cam4docc.io.atomic import atomic_write_json
from cam4docc.tasks import GMO, IGNORE, TASKS, category_id, get_task, gmo_classes_of

#: The forecasters that move the ground-truth present (``reference_forecast``), and all kinds.
PRESENT_KINDS = ("static-oracle", "constant-velocity")
KINDS = PRESENT_KINDS + ("coarse-oracle",)


class ReferenceError(ValueError):
    """A reference forecast cannot be made (unknown kind or task, labels it needs are missing)."""


def _present(labels: io.SequenceLabels, task: int, gmo_classes: str = "one"):
    """Present-frame (t = 0) ground truth: non-ignored labels, and GMO instances with flow and
    the labels of their voxels (GMO, or with eight classes each voxel's category)."""
    index, values = labels.sparse_labels(task, gmo_classes).frame(0)
    keep = values["label"] != IGNORE
    gmo_index, gmo_values = labels.sparse_instances(task).frame(0)
    flow_index, flow = labels.flow(task)[0]
    if not np.array_equal(flow_index, gmo_index):  # both come from sparse_instances(task)
        raise ReferenceError(f"sequence {labels.sequence_id!r}: flow and instances of t = 0 disagree")
    if gmo_classes == "eight":  # each instance voxel's category (a fine voxel's own class)
        from cam4docc.metrics.counts import values_at

        gmo_label = values_at(index, values["label"], gmo_index, 0).astype(np.uint8)
    else:
        gmo_label = np.full(len(gmo_index), GMO, np.uint8)
    return index[keep], values["label"][keep], gmo_index, gmo_values["instance"].astype(np.int64), flow, gmo_label


def _merge(grid: VoxelGrid, gmo: list[tuple[np.ndarray, ...]], gso: np.ndarray, gso_label: int = 2):
    """One frame from GMO parts (flat index, ids, flow M x 3, labels M) and GSO flat indices: GMO voxels
    win over GSO, and the first part wins where GMO parts overlap. Returns (flat, payloads)."""
    flat = np.concatenate([p[0] for p in gmo] + [np.zeros(0, np.int64)])
    ids = np.concatenate([p[1] for p in gmo] + [np.zeros(0, np.int64)])
    flow = np.concatenate([p[2] for p in gmo] + [np.zeros((0, 3), np.float32)])
    labels = np.concatenate([p[3] if len(p) > 3 else np.full(len(p[0]), GMO, np.uint8) for p in gmo]
                            + [np.zeros(0, np.uint8)])
    flat, first = np.unique(flat, return_index=True)  # first occurrence per voxel
    ids, flow, labels = ids[first], flow[first], labels[first]
    gso = np.setdiff1d(gso, flat, assume_unique=True)
    index = np.concatenate([flat, gso])
    label = np.concatenate([labels.astype(np.uint8), np.full(len(gso), gso_label, np.uint8)])
    instance = np.concatenate([ids, np.zeros(len(gso), np.int64)]).astype(np.int32)
    flow = np.concatenate([flow, np.zeros((len(gso), 3), np.float32)]).astype(np.float32)
    return index, {"label": label, "instance": instance, "flow": flow}


def _shift(grid: VoxelGrid, flat: np.ndarray, metres: np.ndarray) -> np.ndarray:
    """Flat indices moved by ``metres`` (3,) rounded to whole voxels; out-of-range ones dropped."""
    return _shift_with(grid, flat, np.zeros(len(flat), np.uint8), metres)[0]


def _shift_with(grid: VoxelGrid, flat: np.ndarray, payload: np.ndarray, metres: np.ndarray):
    """``_shift``, and ``payload`` (one value per voxel of ``flat``) carried along: (flat, payload)."""
    index = grid.unflatten(flat) + np.round(np.asarray(metres) / grid.voxel_size).astype(np.int64)
    inside = grid.in_range(index)
    moved = grid.flatten(index[inside])
    order = np.argsort(moved, kind="stable")
    return moved[order], np.asarray(payload)[inside][order]


def _box_of(instance: io.InstanceMeta, t: int) -> dict[str, Any] | None:
    return next((b for b in instance.boxes if b.get("t") == t), None)


def reference_forecast(labels: io.SequenceLabels, meta: io.SequenceMeta, kind: str, task: int) -> io.SparseFrames:
    """The forecast of one sequence: SparseFrames over t = 0..Nf with payloads ``label``
    (uint8 GMO/GSO), ``instance`` (int32, 0 = none) and ``flow`` (float32 M x 3, metres).
    ``kind``: one of ``PRESENT_KINDS`` (the coarse oracle is ``coarse_oracle_forecast``)."""
    if kind not in PRESENT_KINDS:
        raise ReferenceError(f"unknown reference forecaster {kind!r} (one of {', '.join(PRESENT_KINDS)})")
    grid, num_past, num_future = labels.index.grid, labels.index.num_past, labels.index.num_future
    gmo_classes = gmo_classes_of(labels.index.options)  # an eight-class root: each voxel keeps its category
    row = get_task(task, gmo_classes)
    index, label, gmo_index, gmo_ids, gmo_flow, gmo_label = _present(labels, task, gmo_classes)
    gso = index[label == row.gso] if not row.gmo_only else np.zeros(0, np.int64)
    centres = labels.centres.astype(np.float64)  # (Np + Nf + 1) x (K + 1) x 3, what flow points to
    centre_now = centres[num_past]
    velocity = centres[num_past] - centres[num_past - 1] if num_past >= 1 else np.zeros_like(centre_now)
    velocity = np.where(np.isfinite(velocity), velocity, 0.0)
    if kind == "static-oracle":
        velocity = np.zeros_like(velocity)

    by_id = {i.id: i for i in meta.instances}
    box_mode = labels.index.options.get("box_mode", "oriented")
    frames = [_merge(grid, [(gmo_index, gmo_ids, gmo_flow, gmo_label)], gso, row.gso)]
    for t in range(1, num_future + 1):
        parts = []
        for k in np.unique(gmo_ids).tolist():
            box_now = _box_of(by_id[k], 0) if k in by_id else None
            voxel_label = gmo_label[gmo_ids == k]
            if kind == "constant-velocity" and task in (1, 3) and box_now is not None:
                box_before = _box_of(by_id[k], -1)
                box_velocity = (
                    np.subtract(box_now["centre"], box_before["centre"]) if box_before is not None else np.zeros(3)
                )
                centre = np.asarray(box_now["centre"], np.float64) + t * box_velocity
                rotation = quaternion_to_matrix(box_now["rotation"])
                flat, _ = voxelise_boxes(grid, [(k, centre, np.asarray(box_now["size"]), rotation)], box_mode)
                part_label = np.full(len(flat), _category_of(by_id[k], voxel_label, gmo_classes), np.uint8)
            else:
                flat, part_label = _shift_with(grid, gmo_index[gmo_ids == k], voxel_label, t * velocity[k])
            previous_centre = centre_now[k] + (t - 1) * velocity[k]
            flow = (previous_centre - grid.flat_to_centre(flat)).astype(np.float32)
            parts.append((flat, np.full(len(flat), k, np.int64), flow, part_label))
        frames.append(_merge(grid, parts, gso, row.gso))
    return io.SparseFrames.from_frames(grid.shape, frames)


def _category_of(instance: io.InstanceMeta, voxel_label: np.ndarray, gmo_classes: str) -> int:
    """The label of a moved box's voxels: GMO, or with eight classes the instance's category
    (the most common of its present voxels', else its metadata's ``gmo_class``)."""
    if gmo_classes != "eight":
        return GMO
    categories = voxel_label[(voxel_label >= 1) & (voxel_label <= 8)]
    if len(categories):
        return int(np.bincount(categories).argmax())
    return category_id(instance.gmo_class)


def coarse_targets(labels: io.SequenceLabels, task: int, config) -> tuple[np.ndarray, np.ndarray]:
    """The training targets of one sequence as forecast scores: one-hot block classes
    float32 ``(Nf+1) x C x X' x Y' x Z'`` (C = the task's classes + free; IGNORE blocks and
    classes the task does not score are free) and the block-mean GMO flow float32
    ``(Nf+1) x 3 x X' x Y' x Z'`` (model-voxel units), on the grid of ``config``
    (an ExperimentConfig: ``model.voxel_factor``, ``data.block_rule``)."""
    from cam4docc.data.targets import downsample_flow, downsample_labels
    from cam4docc.tasks import LABEL_CLASSES

    grid, factor = labels.index.grid, config.model.voxel_factor
    gmo_classes = getattr(config.data, "gmo_classes", "one")  # (eight: the categories, as a model of them)
    blocks = downsample_labels(labels.sparse_labels(task, gmo_classes), grid, factor, config.data.block_rule,
                               tuple(LABEL_CLASSES[gmo_classes]))
    scores = np.stack([blocks == c for c in range(get_task(task, gmo_classes).num_classes)], axis=1)
    scores[:, 0] = ~scores[:, 1:].any(axis=1)
    return scores.astype(np.float32), downsample_flow(labels.flow(task), grid, factor)


def coarse_oracle_forecast(labels: io.SequenceLabels, task: int, config, with_flow: bool = True,
                           instance_config=None) -> io.SparseFrames:
    """The coarse-oracle forecast of one sequence (module docstring): ``coarse_targets``
    upsampled to the full grid by ``engine.predict.forecast_to_sparse`` (the model's path), with
    3D instances tracked from the flow by ``instance_config`` (None: the defaults). Returns
    SparseFrames with payloads ``label`` (+ ``instance``, ``flow`` in metres with ``with_flow``)."""
    import torch

    from cam4docc.engine.predict import forecast_to_sparse

    scores, flow = coarse_targets(labels, task, config)
    flow_tensor = torch.from_numpy(flow) if with_flow else None
    return forecast_to_sparse(torch.from_numpy(scores), flow_tensor, config, labels.index.grid,
                              instance_config=instance_config)


def _dense(forecast: io.SparseFrames, with_flow: bool) -> dict[str, np.ndarray]:
    """Dense arrays for ``io.write_prediction``: occupancy, instances, flow T x 3 x X x Y x Z."""
    arrays = {
        "occupancy": forecast.to_dense("label", np.uint8, 0),
        "instances": forecast.to_dense("instance", np.int32, 0),
    }
    if with_flow:
        frames, voxels = forecast.num_frames, int(np.prod(forecast.shape))
        flow = np.zeros((frames, 3, voxels), np.float32)
        frame_of = np.repeat(np.arange(frames), np.diff(forecast.offsets))
        for axis in range(3):
            flow[frame_of, axis, forecast.index] = forecast.values["flow"][:, axis]
        arrays["flow"] = flow.reshape((frames, 3) + tuple(forecast.shape))
    return arrays


def reference_writer(kind: str, task: int, index: io.DatasetIndex, gt_root: str | os.PathLike, with_flow: bool,
                     config=None, instance_config=None) -> dict[str, Any]:
    """The writer record of a reference's prediction folder (``io.predictions.claim_folder``):
    its name and every option its forecasts depend on (the root it forecasts, flow or not, and
    the coarse oracle's grid, block rule and instance tracking), then what they are (task,
    classes, grid)."""
    options: dict[str, Any] = {"data": str(Path(gt_root).resolve()), "with_flow": bool(with_flow)}
    if kind == "coarse-oracle":
        from cam4docc.instances import InstanceConfig

        options.update(voxel_factor=config.model.voxel_factor, block_rule=config.data.block_rule,
                       instances=dataclasses.asdict(instance_config or InstanceConfig()))
    return {"method": "reference", "reference": kind, "options": options,
            **io.predictions.forecast_fields(task, index.grid, _forecast_classes(kind, index, config))}


def _forecast_classes(kind: str, index: io.DatasetIndex, config=None) -> str:
    """The ``gmo_classes`` of a reference's forecasts: a root's own for the ones that move its
    present (``PRESENT_KINDS``); the coarse oracle's are its preset's ``data.gmo_classes``."""
    if kind in PRESENT_KINDS:
        return gmo_classes_of(index.options)
    return getattr(getattr(config, "data", None), "gmo_classes", "one")


def predict_reference(
    gt_root: str | os.PathLike,
    out_dir: str | os.PathLike,
    kind: str,
    task: int,
    split: str | None = None,
    with_flow: bool = True,
    progress: bool = True,
    config=None,
    instance_config=None,
    overwrite: bool = False,
) -> list[str]:
    """Write the ``kind`` reference forecast of every sequence of ``gt_root`` (one split or
    all) to ``out_dir`` via ``io.write_prediction`` (occupancy of the task's classes,
    instances, and flow unless ``with_flow`` is False), plus ``out_dir/reference.json``
    (what was run, how many sequences, seconds). Returns the sequence ids written.
    ``config``: the ExperimentConfig whose model grid and block rule the coarse oracle uses
    (required for it, unused by the others); ``instance_config``: how the coarse oracle tracks
    its 3D instances from the flow (an ``instances.InstanceConfig``; None: the defaults; the
    other kinds take the labels' instances). ``out_dir`` is claimed for this forecaster
    (``reference_writer``; ``overwrite`` deletes another writer's forecasts, which are refused
    otherwise: ``io.predictions.claim_folder``)."""
    if kind not in KINDS:
        raise ReferenceError(f"unknown reference forecaster {kind!r} (one of {', '.join(KINDS)})")
    if kind == "coarse-oracle" and config is None:
        raise ReferenceError("the coarse oracle needs the experiment preset of the model grid (--config NAME)")
    if task not in TASKS:
        raise ReferenceError(f"task must be one of {tuple(TASKS)}, got {task!r}")
    index = io.read_index(gt_root)
    if TASKS[task].fine and not index.has_fine:
        raise ReferenceError(f"{gt_root}: task {task} needs fine-grained labels; this root was built without them")
    sequences = io.list_sequences(gt_root, split)
    if not sequences:
        raise ReferenceError(f"{gt_root}: no sequences{f' in split {split!r}' if split else ''}")
    if kind == "coarse-oracle":
        from cam4docc.engine.train import adopt_built_grid

        config = adopt_built_grid(copy.deepcopy(config), gt_root)
    writer = reference_writer(kind, task, index, gt_root, with_flow, config, instance_config)
    io.predictions.claim_folder(out_dir, writer, overwrite=overwrite)
    start = time.perf_counter()
    for sequence_id in tqdm(sequences, desc=kind, unit="seq", disable=not progress):
        labels = io.SequenceLabels(gt_root, sequence_id)
        if kind == "coarse-oracle":
            oracle = coarse_oracle_forecast(labels, task, config, with_flow, instance_config)
            io.write_sparse_prediction(out_dir, sequence_id, oracle)
            continue
        forecast = reference_forecast(labels, io.read_meta(gt_root, sequence_id), kind, task)
        io.write_prediction(out_dir, sequence_id, **_dense(forecast, with_flow))
    atomic_write_json(
        Path(out_dir) / "reference.json",
        {
            "reference": kind,
            "task": task,
            "gt_root": str(gt_root),
            "split": split,
            "with_flow": with_flow,
            **({"voxel_factor": config.model.voxel_factor, "block_rule": config.data.block_rule}
               if kind == "coarse-oracle" else {}),
            "sequences": len(sequences),
            "seconds": round(time.perf_counter() - start, 3),
        },
    )
    return sequences
