"""OCFNet* (supplementary "3D Instance Prediction"): OCFNet's occupancy with a combined flow.

Occupancy is OCFNet's (the paper's OCFNet-dagger) everywhere. Flow: on the voxels that both
OCFNet and PowerBEV-3D forecast as GMO, PowerBEV-3D's (its BEV flow replicated along z);
on OCFNet's other GMO voxels, OCFNet's own. Instances then come from the combined forecast by
the usual pipeline (``cam4docc.instances``: centres at t = 0, association by the flow).

``combine_ocfnet_star(ocfnet_pred_dir, powerbev_pred_dir, out_dir, grid=... or data_root=...)``
reads two prediction folders (``cam4docc predict`` output, with flow) and writes one with
instance ids in the same format (``io.write_sparse_prediction``: no dense full-grid flow), plus
``OUT/result.json`` (counts and options).
``cam4docc ocfnet-star --ocfnet DIR --powerbev DIR --out DIR --data BUILT`` does the same.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from cam4docc import io
from cam4docc.arguments import add_data, add_override_renames, add_overrides
from cam4docc.config import load_section
from cam4docc.geometry import VoxelGrid
from cam4docc.instances.centres import InstanceConfig
from cam4docc.instances.tracking import track_flat
from cam4docc.io.atomic import atomic_write_json
from cam4docc.io.predictions import prediction_path
from cam4docc.tasks import TASKS


class CombineError(ValueError):
    """The two forecasts cannot be combined; the message names the file and the problem."""


def _gmo_with_flow(pred: io.SparseFrames, t: int, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices ``M`` of frame t's GMO voxels and their flow ``M x 3`` (metres)."""
    index, values = pred.frame(t)
    if "flow" not in values:
        raise CombineError(f"{path}: the forecast stores no flow (predict it without --no-flow)")
    gmo = values["label"] == io.GMO
    return index[gmo], np.asarray(values["flow"][gmo], np.float32)


def combine_frames(ocfnet: io.SparseFrames, powerbev: io.SparseFrames, ocfnet_path: Path | str = "OCFNet",
                   powerbev_path: Path | str = "PowerBEV-3D") -> tuple[list[np.ndarray], list[np.ndarray], int]:
    """The OCFNet* GMO voxels and flow of one sequence.

    Returns per frame t = 0..Nf OCFNet's GMO flat indices ``M_t`` and the combined flow
    ``M_t x 3`` (metres: PowerBEV-3D's where it forecasts GMO too, else OCFNet's), and the
    number of voxels (all frames) that took PowerBEV-3D's flow."""
    if ocfnet.shape != powerbev.shape or ocfnet.num_frames != powerbev.num_frames:
        raise CombineError(
            f"{powerbev_path}: {powerbev.num_frames} frames over {powerbev.shape} do not match "
            f"{ocfnet_path}: {ocfnet.num_frames} frames over {ocfnet.shape}"
        )
    indices, flows, replaced = [], [], 0
    for t in range(ocfnet.num_frames):
        index, flow = _gmo_with_flow(ocfnet, t, Path(ocfnet_path))
        other_index, other_flow = _gmo_with_flow(powerbev, t, Path(powerbev_path))
        _, mine, theirs = np.intersect1d(index, other_index, assume_unique=True, return_indices=True)
        flow = flow.copy()
        flow[mine] = other_flow[theirs]
        replaced += len(mine)
        indices.append(index)
        flows.append(flow)
    return indices, flows, replaced


def combine_ocfnet_star(
    ocfnet_pred_dir: str | os.PathLike,
    powerbev_pred_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    grid: VoxelGrid | None = None,
    data_root: str | os.PathLike | None = None,
    sequence_ids: Sequence[str] | None = None,
    instance_config: InstanceConfig | None = None,
    with_flow: bool = True,
    device: str = "cpu",
    progress: bool = True,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Write the OCFNet* forecast of every sequence to ``out_dir`` (with instance ids).

    ``grid``: the forecasts' voxel grid (metres), or ``data_root``: a built root whose grid
    it is. ``sequence_ids``: default every ``<id>.npz`` in ``ocfnet_pred_dir``; each must
    also be in ``powerbev_pred_dir``. ``with_flow``: also store the combined flow (on GMO
    voxels; 0 on the others). Returns (and writes to
    ``OUT/result.json``) the counts: sequences, GMO voxels, voxels with PowerBEV-3D's flow."""
    ocfnet_dir, powerbev_dir, out = Path(ocfnet_pred_dir), Path(powerbev_pred_dir), Path(out_dir)
    if grid is None:
        if data_root is None:
            raise CombineError("combine_ocfnet_star: give the forecasts' grid or a built root (data_root)")
        grid = io.read_index(data_root).grid
    for folder in (ocfnet_dir, powerbev_dir):
        if not folder.is_dir():
            raise CombineError(f"prediction folder {folder} does not exist")
    if sequence_ids is None:
        sequence_ids = sorted(p.stem for p in ocfnet_dir.glob("*.npz"))
    if not sequence_ids:
        raise CombineError(f"{ocfnet_dir}: no forecasts (<sequence_id>.npz)")
    instance_config = instance_config or InstanceConfig()
    if len({ocfnet_dir.resolve(), powerbev_dir.resolve(), out.resolve()}) < 3:
        raise CombineError(f"--ocfnet {ocfnet_dir}, --powerbev {powerbev_dir} and --out {out} must be three folders")
    for folder in (ocfnet_dir, powerbev_dir):  # each input is one method's forecast
        io.predictions.check_one_writer(folder, list(sequence_ids))
    io.predictions.claim_folder(out, _writer(ocfnet_dir, powerbev_dir, grid), overwrite=overwrite)
    started = time.time()
    gmo_voxels = replaced_voxels = 0
    for sequence_id in tqdm(sequence_ids, desc="OCFNet*", unit="seq", disable=not progress):
        paths = prediction_path(ocfnet_dir, sequence_id), prediction_path(powerbev_dir, sequence_id)
        ocfnet = io.read_sparse_prediction(ocfnet_dir, sequence_id, grid_shape=grid.shape)  # (refused on another grid)
        if not paths[1].is_file():
            raise CombineError(f"sequence {sequence_id!r}: no PowerBEV-3D forecast {paths[1]}")
        powerbev = io.read_sparse_prediction(powerbev_dir, sequence_id, grid_shape=grid.shape)
        indices, flows, replaced = combine_frames(ocfnet, powerbev, *paths)
        instances = track_flat(indices, flows, grid, config=instance_config, device=device)
        frames = []
        for t, (gmo_index, gmo_flow) in enumerate(zip(indices, flows)):
            index, values = ocfnet.frame(t)
            at = np.searchsorted(index, gmo_index)  # GMO voxels among the occupied ones (both sorted)
            ids_index, ids = instances.frame(t)
            instance = np.zeros(len(index), np.int32)
            instance[at] = ids["instance"][np.searchsorted(ids_index, gmo_index)]
            payload = {"label": values["label"], "instance": instance}
            if with_flow:
                flow = np.zeros((len(index), 3), np.float32)
                flow[at] = gmo_flow
                payload["flow"] = flow
            frames.append((index, payload))
        io.write_sparse_prediction(out, sequence_id, io.SparseFrames.from_frames(ocfnet.shape, frames))
        gmo_voxels += sum(len(i) for i in indices)
        replaced_voxels += replaced
    result = {
        "method": "OCFNet*",
        "ocfnet": str(ocfnet_dir),
        "powerbev": str(powerbev_dir),
        "sequences": len(sequence_ids),
        "gmo_voxels": int(gmo_voxels),
        "voxels_with_powerbev_flow": int(replaced_voxels),
        "seconds": round(time.time() - started, 3),
        "config": {"grid": {"lower": list(grid.lower), "upper": list(grid.upper), "voxel_size": grid.voxel_size},
                   "instances": dataclasses.asdict(instance_config), "with_flow": with_flow},
    }
    atomic_write_json(out / "result.json", result)
    return result


def _writer(ocfnet_dir: Path, powerbev_dir: Path, grid: VoxelGrid) -> dict[str, Any]:
    """The OCFNet* folder's writer record: its two input folders and their writers' ids (their
    models' content), and OCFNet's task, whose classes it keeps (``io.predictions.forecast_fields``),
    when OCFNet's ``writer.json`` names one."""
    record: dict[str, Any] = {"method": "ocfnet-star"}
    writers = {}
    for name, folder in (("ocfnet", ocfnet_dir), ("powerbev", powerbev_dir)):
        record[name] = str(folder.resolve())
        writers[name] = io.predictions.read_writer(folder)
        if writers[name] is not None:
            record[f"{name}_writer"] = io.predictions.writer_id(writers[name])
    task = (writers["ocfnet"] or {}).get("task")
    if task in TASKS:
        return {**record, **io.predictions.forecast_fields(task, grid)}
    return {**record, "grid": io.predictions.grid_fields(grid)}


# --------------------------------------------------------------------------- command line
EXAMPLE = "cam4docc ocfnet-star --ocfnet pred/ocfnet --powerbev pred/powerbev3d --out pred/ocfnet-star --data built"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ocfnet", required=True, help="OCFNet (dagger) forecasts with flow (cam4docc predict)")
    parser.add_argument("--powerbev", required=True, help="PowerBEV-3D forecasts with flow of the same sequences")
    parser.add_argument("--out", required=True, help="folder for the OCFNet* forecasts (with instance ids)")
    add_data(parser, help="built root the forecasts are on (for the grid)")
    parser.add_argument("--no-flow", action="store_true", help="store occupancy and instances only")
    parser.add_argument("--device", default="cpu", help="device of the instance association (cpu, cuda)")
    parser.add_argument("--overwrite", action="store_true", help="delete the forecasts already in --out")
    add_overrides(parser, ("instances",), "instances.min_mass=5 instances.window=3")
    add_override_renames(parser, ("--instances",), "instances.min_mass=5")


def run(args: argparse.Namespace) -> int:
    from cam4docc.errors import UserError

    try:
        result = combine_ocfnet_star(args.ocfnet, args.powerbev, args.out, data_root=args.data,
                                     instance_config=load_section(InstanceConfig, None, "instances", args.overrides),
                                     with_flow=not args.no_flow, device=args.device, overwrite=args.overwrite)
    except ValueError as error:
        raise UserError(str(error)) from error
    share = result["voxels_with_powerbev_flow"] / max(result["gmo_voxels"], 1)
    print(f"wrote {result['sequences']} OCFNet* forecasts to {args.out} "
          f"({100 * share:.1f} % of GMO voxels take PowerBEV-3D's flow)")
    return 0
