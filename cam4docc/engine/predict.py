"""``cam4docc predict --ckpt CKPT --data BUILT --out PRED [--split val]``.

Runs a trained checkpoint over a split and writes one prediction file per sequence through
``cam4docc.io.write_prediction``: occupancy on the full grid (trilinear upsampling of the
logits, then argmax, as the paper does, after the checkpoint's decision rule
``model.logit_adjustment``, ``cam4docc.models.decision``) and 3D backward centripetal flow in metres (the
trilinearly upsampled model-voxel flow x the model voxel size), kept only on voxels predicted
GMO so the files stay small. Writes ``PRED/config.yaml`` and ``PRED/result.json`` (first as
"running", so ``--resume`` can go on with a run that stopped). A model with
its own BEV output (PowerBEV: ``bev_forecast``) also writes it, ``PRED/bev/<sequence_id>.npz``
(``io.bev``), scored by ``cam4docc eval --protocol bev``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from cam4docc import io
from cam4docc.arguments import add_data, add_override_renames, add_overrides
from cam4docc.config import load_section, save_config
from cam4docc.data import OccupancyDataset, make_loader
from cam4docc.engine.config import ExperimentConfig
from cam4docc.engine.module import load_checkpoint
from cam4docc.errors import UserError
from cam4docc.instances import InstanceConfig, track_flat
from cam4docc.io import bev as bev_io
from cam4docc.io.atomic import atomic_write_json

#: The one model.* override ``predict --ckpt`` takes: the decision rule (``cam4docc.models.decision``).
DECISION_KEY = "model.logit_adjustment"

EXAMPLE = (
    "cam4docc predict --ckpt runs/tiny/checkpoints/last.ckpt --data built --out pred --split val instances.min_mass=5"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ckpt", help="training checkpoint (.ckpt); not with --reference")
    parser.add_argument("--reference", choices=("static-oracle", "constant-velocity", "coarse-oracle"),
                        help="write a no-learning reference forecast of the ground truth instead (engine/reference.py)")
    parser.add_argument(
        "--config",
        default=None,
        help="experiment preset or YAML whose model grid and data.block_rule --reference coarse-oracle uses",
    )
    parser.add_argument("--task", type=int, default=1, help="task (1-4) of the --reference forecast")
    add_data(parser)
    parser.add_argument("--out", required=True, help="folder for the prediction files")
    parser.add_argument("--split", default="val", help="split to forecast, or 'all' (default: val, as cam4docc eval)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--dataroot", default=None, help="where the camera images are, if not the index's")
    parser.add_argument("--no-flow", action="store_true", help="store occupancy only")
    parser.add_argument("--max-sequences", type=int, default=None, help="forecast only the first N sequences")
    parser.add_argument("--chunk-size", type=int, default=32, help="x-slab size of the full-grid upsampling")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete the forecasts already in --out (by default a folder of another writer is refused)")
    parser.add_argument("--resume", action="store_true",
                        help="keep the forecasts already in --out (a run of the same checkpoint and settings that "
                             "stopped) and forecast only the sequences it has not written")
    parser.add_argument("--allow-partial", action="store_true",
                        help="accept a built root whose build did not finish or skipped sequences")
    # model.* / data.*: the --config of --reference coarse-oracle
    add_overrides(parser, ("instances", "model", "data"), "instances.min_mass=5 instances.window=3")
    add_override_renames(parser, ("--instances",), "instances.min_mass=5")


def checkpoint_writer(ckpt: str | Path, task: int, grid, gmo_classes: str = "one") -> dict[str, Any]:
    """The writer record of a checkpoint's prediction folder (``io.predictions.claim_folder``):
    its path, its content's SHA-256 (the same path retrained is another writer: ~1.3 s of CPU a GB,
    docs/format.md) and what it forecasts (task, classes, ``grid``: the root's VoxelGrid; a model
    trained with ``data.gmo_classes=eight`` forecasts the eight categories: ``gmo_classes``)."""
    return {"method": "checkpoint", "checkpoint": str(Path(ckpt).resolve()),
            "checkpoint_sha256": io.predictions.file_sha256(ckpt),
            **io.predictions.forecast_fields(task, grid, gmo_classes)}


def _gmo_mask(label, config: ExperimentConfig):
    """Which forecast class ids are GMO (numpy or torch): 1, or 1..8 for a model of eight classes."""
    if getattr(config.data, "gmo_classes", "one") == "eight":
        return (label >= 1) & (label <= 8)
    return label == io.GMO


def check_inputs(args: argparse.Namespace) -> None:
    """Refuse, before any work: --ckpt with --reference, an unfinished build, a split the root
    lacks. (The --out folder is claimed by the writer once its model is known: a checkpoint
    after it has loaded, ``predict``; a reference in ``engine.reference.predict_reference``.)"""
    from cam4docc.io.build_check import check_complete_build

    if args.ckpt and args.reference:
        raise UserError("give --ckpt or --reference, not both (a reference forecast uses no checkpoint)")
    check_complete_build(args.data, allow_partial=args.allow_partial)
    split = None if args.split == "all" else io.paths.safe_name(args.split, "--split")
    if (split is not None and not (Path(args.data) / split).is_dir()) or not io.list_sequences(args.data, split):
        splits = sorted(p.name for p in Path(args.data).iterdir() if p.is_dir())
        raise UserError(f"--split {args.split!r}: {args.data} has no sequences in it (splits: {', '.join(splits)})")


def _split(args: argparse.Namespace) -> str | None:
    """The split to forecast: None for every split (``--split all``)."""
    return None if args.split == "all" else args.split


def run(args: argparse.Namespace) -> int:
    if args.reference:
        check_inputs(args)
        from cam4docc.engine.reference import predict_reference

        try:
            config = None
            if args.config is not None:
                from cam4docc.engine.config import load_experiment

                overrides = [o for o in args.overrides if not o.startswith("instances.")]
                config = load_experiment(args.config, overrides + [f"task={args.task}"])
            tracked = [o for o in args.overrides if o.startswith("instances.")]
            if tracked and args.reference != "coarse-oracle":
                raise UserError(f"predict --reference {args.reference}: {' '.join(tracked)}: it takes the labels' "
                                "instances; instances.* apply to instances tracked from a forecast's flow "
                                "(--ckpt, --reference coarse-oracle)")
            written = predict_reference(args.data, args.out, args.reference, args.task, split=_split(args),
                                        with_flow=not args.no_flow, config=config,
                                        instance_config=load_section(InstanceConfig, None, "instances", tracked),
                                        overwrite=args.overwrite)
        except ValueError as error:
            raise UserError(str(error)) from error
        print(f"wrote {len(written)} {args.reference} predictions (task {args.task}) to {args.out}")
        return 0
    if not args.ckpt:
        raise UserError(
            "give --ckpt (a trained checkpoint) or --reference static-oracle|constant-velocity|coarse-oracle"
        )
    decision = [o for o in args.overrides if o.startswith(f"{DECISION_KEY}=")]
    ignored = [o for o in args.overrides if not o.startswith("instances.") and o not in decision]
    if ignored:  # a checkpoint carries its own model and data settings
        raise UserError(f"predict --ckpt: {' '.join(ignored)}: model.* and data.* overrides apply to --reference "
                        "only; a checkpoint forecasts with the model and data settings it was trained with "
                        f"(and its decision rule, which {DECISION_KEY}=TAU replaces)")
    logit_adjustment = None
    if decision:
        try:
            logit_adjustment = float(decision[-1].split("=", 1)[1])
        except ValueError as error:
            raise UserError(f"predict: {decision[-1]}: not a number") from error
    instance_config = load_section(InstanceConfig, None, "instances", [o for o in args.overrides if o not in decision])
    check_inputs(args)
    try:
        result = predict(
            args.ckpt, args.data, args.out, split=_split(args), device=args.device, batch_size=args.batch_size,
            workers=args.workers, dataroot=args.dataroot, with_flow=not args.no_flow,
            max_sequences=args.max_sequences, chunk_size=args.chunk_size, instance_config=instance_config,
            overwrite=args.overwrite, logit_adjustment=logit_adjustment, resume=args.resume,
        )
    except ValueError as error:  # DataError and friends from the data layer
        raise UserError(str(error)) from error
    kept = f", kept the {result['kept']} written before" if args.resume else ""
    print(f"wrote {result['sequences']} predictions to {args.out} ({result['seconds_per_sequence']:.3f} s/sequence)"
          + kept)
    return 0


def forecast_settings(config: ExperimentConfig, split: str | None, with_flow: bool,
                      instance_config: InstanceConfig) -> dict[str, Any]:
    """What decides a checkpoint's forecast files beside its weights (which the folder's writer
    record holds): the model config with its decision rule, task, split, flow and the instance
    options, as JSON values (a resumed run must match them)."""
    return json.loads(json.dumps({
        "model": dataclasses.asdict(config.model), "task": config.task, "split": split, "flow": with_flow,
        "instances": dataclasses.asdict(instance_config) if with_flow else None,
    }))


def unwritten_sequences(out: Path, sequence_ids: list[str], settings: dict[str, Any]) -> list[str]:
    """The sequences of ``sequence_ids`` without a forecast in ``out``, for ``predict(resume=True)``;
    UserError when ``out``'s run had other settings (naming them) or left no record of them."""
    record = out / "result.json"
    written = [s for s in sequence_ids if io.predictions.prediction_path(out, s).is_file()]
    if not record.is_file():
        if written:
            raise UserError(f"{record}: missing, so the settings of the {len(written)} forecasts in {out} are "
                            "unknown: --overwrite to forecast them again")
        return list(sequence_ids)
    before = json.loads(record.read_text()).get("settings") or {}
    if before != settings:
        differ = []
        for key, value in settings.items():
            if isinstance(value, dict) and isinstance(before.get(key), dict):
                differ += [f"{key}.{field}" for field in value if before[key].get(field) != value[field]]
            elif before.get(key) != value:
                differ.append(key)
        raise UserError(f"predict --resume: {out} was forecast with other settings ({', '.join(differ)}); give "
                        "the same checkpoint, split and options, or --overwrite")
    done = set(written)
    return [s for s in sequence_ids if s not in done]


def forecast_to_grid(
    occupancy_logits: torch.Tensor, flow: torch.Tensor | None, config: ExperimentConfig,
    full_shape: tuple[int, int, int], chunk_size: int = 32,
) -> tuple[np.ndarray, np.ndarray | None]:
    """One sequence's outputs -> full-grid arrays for ``write_prediction``.

    occupancy_logits ``(Nf+1) x C x X' x Y' x Z'``, flow ``(Nf+1) x 3 x X' x Y' x Z'`` (model-voxel
    units) -> occupancy uint8 ``(Nf+1) x X x Y x Z`` (class ids 0 free, 1 GMO, 2 GSO) and flow
    float32 ``(Nf+1) x 3 x X x Y x Z`` in metres, zero outside predicted GMO voxels."""
    from cam4docc.models import upsample_to_grid

    upsampled = upsample_to_grid(occupancy_logits, full_shape, chunk_size=chunk_size, flow=flow)
    occupancy = upsampled.classes.cpu().numpy()
    if upsampled.flow is None:
        return occupancy, None
    metres = upsampled.flow.cpu().numpy() * np.float32(config.model.voxel_grid().voxel_size)
    metres *= _gmo_mask(occupancy, config)[:, None]
    return occupancy, metres


def forecast_to_sparse(
    occupancy_logits: torch.Tensor, flow: torch.Tensor | None, config: ExperimentConfig, grid,
    chunk_size: int = 32, device: str | torch.device = "cpu", instance_config: InstanceConfig | None = None,
) -> io.SparseFrames:
    """One sequence's outputs -> the stored forecast (what ``io.write_sparse_prediction`` takes),
    without any dense full-grid flow: the same files as ``forecast_to_grid`` +
    ``instances_from_forecast`` + ``io.write_prediction``, in a fraction of the time and memory.

    occupancy_logits ``(Nf+1) x C x X' x Y' x Z'``, flow ``(Nf+1) x 3 x X' x Y' x Z'`` (model-voxel
    units), grid: the full VoxelGrid. Classes are upsampled on the full grid (uint8 only); the
    flow is sampled trilinearly at the predicted GMO voxels only, then tracked (``track_flat`` with
    ``instance_config``, an InstanceConfig; None: its defaults).
    The classes are evaluated only near coarse voxels that score above free
    (``occupied_classes_sparse``); ``chunk_size`` is unused here (kept for the dense path's callers).
    Returns SparseFrames with payloads ``label`` (+ ``instance``, ``flow`` in metres when flow is given)."""
    from cam4docc.models import occupied_classes_sparse, sample_upsampled

    shape = tuple(int(v) for v in grid.shape)
    model_voxel = np.float32(config.model.voxel_grid().voxel_size)
    flats, labels, gmo_flats, gmo_flows = [], [], [], []
    for t, (flat, label) in enumerate(occupied_classes_sparse(occupancy_logits, shape)):
        flat, label = flat.cpu().numpy(), label.cpu().numpy()
        flats.append(flat)
        labels.append(label)
        if flow is not None:
            gmo = flat[_gmo_mask(labels[-1], config)]
            coords = torch.from_numpy(grid.unflatten(gmo)).to(flow.device)
            vectors = sample_upsampled(flow[t].float(), coords, shape).T.cpu().numpy() * model_voxel
            gmo_flats.append(gmo)
            gmo_flows.append(vectors.astype(np.float32))
    if flow is None:
        return io.SparseFrames.from_frames(shape, [(f, {"label": v}) for f, v in zip(flats, labels)])
    tracked = track_flat(gmo_flats, gmo_flows, grid, config=instance_config, device=device)
    frames = []
    for t, (flat, label) in enumerate(zip(flats, labels)):
        is_gmo = _gmo_mask(label, config)
        tracked_index, tracked_values = tracked.frame(t)
        instance = np.zeros(len(flat), np.int32)
        instance[is_gmo] = tracked_values["instance"]  # both sorted by flat index
        vectors = np.zeros((len(flat), 3), np.float32)
        vectors[is_gmo] = gmo_flows[t]
        frames.append((flat, {"label": label, "instance": instance, "flow": vectors}))
    return io.SparseFrames.from_frames(shape, frames)


def sample_forecast(model, outputs: dict, b: int, config: ExperimentConfig, grid, with_flow: bool,
                    chunk_size: int, device: str, instance_config: InstanceConfig) -> io.SparseFrames:
    """Sample ``b`` of a batch's ``outputs`` -> its stored forecast (``io.write_sparse_prediction``):
    classes on the full ``grid`` after the config's decision rule, flow and 3D instances
    (``cam4docc.instances``) only at the predicted GMO voxels, the files of the dense
    ``forecast_to_grid`` path; a model with its own full-grid forecast (PowerBEV-3D: its BEV
    instances lifted as the reference lifts them) makes it itself."""
    from cam4docc.models import decision_logits

    if hasattr(model, "sparse_forecast"):
        return model.sparse_forecast(outputs, b, grid, with_flow)
    scores = decision_logits(outputs["occupancy_logits"][b].float(), config.model)
    return forecast_to_sparse(scores, outputs["flow"][b].float() if with_flow else None, config, grid, chunk_size,
                              device=device, instance_config=instance_config)


def load_forecaster(ckpt: str, device: str, logit_adjustment: float | None) -> tuple[ExperimentConfig, torch.nn.Module]:
    """A checkpoint's config (its decision rule replaced by ``logit_adjustment`` unless None;
    ConfigError, a ValueError, when that is not valid) and its model in eval mode on ``device``."""
    from cam4docc.models import build_model

    config, state, _ = load_checkpoint(ckpt)
    if logit_adjustment is not None:
        config.model = dataclasses.replace(config.model, logit_adjustment=float(logit_adjustment))
    # the checkpoint holds every weight: no ImageNet start to fetch (model.pretrained)
    model = build_model(dataclasses.replace(config.model, pretrained=None, pretrained_path=None))
    model.load_state_dict(state)
    return config, model.to(device).eval()


@torch.no_grad()
def predict(
    ckpt: str, data_root: str, out: str, split: str = "val", device: str = "cpu", batch_size: int = 1,
    workers: int = 2, dataroot: str | None = None, with_flow: bool = True, max_sequences: int | None = None,
    chunk_size: int = 32, instance_config: InstanceConfig | None = None, overwrite: bool = False,
    logit_adjustment: float | None = None, resume: bool = False,
) -> dict[str, Any]:
    """Forecast every sequence of ``split`` (None: of every split); returns (and writes to OUT/result.json) a summary.
    ``instance_config``: the 3D instance options (an InstanceConfig; None: its defaults). OUT is
    claimed (``checkpoint_writer``; ``overwrite`` deletes another writer's forecasts) only once
    the checkpoint has loaded, so a refused checkpoint leaves OUT as it was. ``logit_adjustment``:
    the decision rule to forecast with (``cam4docc.models.decision``; None: the checkpoint's own
    ``model.logit_adjustment``), written to OUT/config.yaml with the rest. ``resume``: keep the
    forecasts of a run that stopped (its OUT/result.json, written at the start with status
    "running", must hold the same settings: ``forecast_settings``) and forecast the sequences it had
    not written; each file is written atomically, so one that exists is whole."""
    if resume and overwrite:
        raise UserError("predict: --resume keeps the forecasts in --out and --overwrite deletes them: give one")
    instance_config = instance_config or InstanceConfig()
    config, model = load_forecaster(ckpt, device, logit_adjustment)
    config.data.batch_size, config.data.workers = batch_size, workers
    config.data.max_sequences = max_sequences
    if dataroot is not None:
        config.data.dataroot = dataroot
    config.data.full_resolution_labels = False
    index = io.read_index(data_root)
    dataset = OccupancyDataset(data_root, split, config.task, config.input_spec(), config.data, train=False)
    model_grid = (tuple(config.model.grid.lower), tuple(config.model.grid.upper), config.model.grid.voxel_size)
    if (tuple(index.grid.lower), tuple(index.grid.upper), index.grid.voxel_size) != model_grid:
        raise ValueError(
            f"{data_root}: grid {index.grid} differs from the checkpoint's model grid {config.model.grid}"
        )
    # refused when another writer's files are there (the same checkpoint path retrained included)
    out_path = io.predictions.claim_folder(
        out, checkpoint_writer(ckpt, config.task, index.grid, getattr(config.data, "gmo_classes", "one")), overwrite)
    settings = forecast_settings(config, split, with_flow, instance_config)
    requested = len(dataset)
    if resume:
        dataset.sequence_ids = unwritten_sequences(out_path, dataset.sequence_ids, settings)
    save_config(config, out_path / "config.yaml")
    atomic_write_json(out_path / "result.json", {"status": "running", "settings": settings})
    writes_bev = hasattr(model, "bev_forecast")  # PowerBEV: its own BEV output too (io.bev, PRED/bev/)
    if writes_bev:
        if not resume:  # claim_folder let us write here: BEV forecasts there are ours to replace
            for stale in sorted((out_path / bev_io.BEV_DIR).glob("*.npz")):
                stale.unlink()
        bev_writer = io.predictions.writer_id(io.predictions.read_writer(out_path))
    started = time.time()
    count = 0
    for batch in tqdm(make_loader(dataset, config.data, shuffle=False), desc="predict", unit="batch"):
        inputs = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
        outputs = model(inputs)
        for b, sequence_id in enumerate(batch["sequence_id"]):
            if not all(bool(torch.isfinite(outputs[key][b]).all()) for key in ("occupancy_logits", "flow")):
                raise ValueError(f"{ckpt}: non-finite occupancy logits or flow on sequence {sequence_id!r}")
            forecast = sample_forecast(model, outputs, b, config, index.grid, with_flow, chunk_size, device,
                                       instance_config)
            io.write_sparse_prediction(out_path, sequence_id, forecast)
            if writes_bev:
                bev = model.bev_forecast(outputs, b)
                bev_io.write_bev_forecast(out_path, sequence_id, bev["segmentation"], bev["instance"], bev["x_bound"],
                                          bev["y_bound"], writer=bev_writer)
            count += 1
    elapsed = time.time() - started
    result = {
        "status": "complete", "settings": settings,
        "checkpoint": str(ckpt), "data": str(data_root), "split": split, "task": config.task, "sequences": count,
        "kept": requested - count, "seconds": round(elapsed, 3), "seconds_per_sequence": elapsed / max(count, 1),
        "flow": with_flow, "instances": dataclasses.asdict(instance_config) if with_flow else None,
    }
    atomic_write_json(out_path / "result.json", result)
    return result
