"""What a picture shows, read through ``cam4docc.io``: occupancy layers of one sequence.

A ``OccupancyLayers`` holds, per output frame t = 0..Nf, the flat indices of the GMO voxels
(with their instance ids and 3D backward centripetal flow when known) and of the GSO voxels,
either from built ground-truth labels or from a stored forecast. Everything stays sparse, so
the full 512 x 512 x 40 grid costs only what is occupied.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from cam4docc import io
from cam4docc.geometry import VoxelGrid
from cam4docc.io.paths import safe_child
from cam4docc.tasks import TASKS

#: The camera layout of the figures: front row, back row (nuScenes / Lyft channel names).
CAMERA_LAYOUT = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)


@dataclasses.dataclass
class OccupancyLayers:
    """Occupancy of one sequence for the output frames t = 0..Nf (index t of each list).

    gmo[t]: int64 (M_t,) flat voxel indices of GMO voxels.
    instance[t]: int64 (M_t,) instance ids of those voxels (0 = none), or None if unknown.
    flow[t]: float32 (M_t x 3) backward centripetal flow in metres, or None if unknown.
    gso[t]: int64 (S_t,) flat indices of GSO voxels (empty when the task has none).
    gso_is_context: True when the GSO is not part of the task (tasks 1, 2) but drawn as context.
    """

    grid: VoxelGrid
    name: str
    gmo: list[np.ndarray]
    instance: list[np.ndarray | None]
    flow: list[np.ndarray | None]
    gso: list[np.ndarray]
    gso_is_context: bool = False

    @property
    def num_frames(self) -> int:
        return len(self.gmo)


def load_ground_truth(root: str | os.PathLike, sequence_id: str, task: int = 1) -> OccupancyLayers:
    """The built labels of ``task`` (1-4) of one sequence as layers (GMO with instances and
    flow; GSO of the task, or for tasks 1 and 2 the fine GSO as context when the root has it)."""
    labels = io.SequenceLabels(root, sequence_id)
    sparse = labels.sparse_labels(task)
    instances = labels.sparse_instances(task)
    flows = labels.flow(task)
    context = None
    if TASKS[task].gmo_only and labels.fine is not None:
        context = labels.sparse_labels(4)
    gmo, instance, flow, gso = [], [], [], []
    for t in range(sparse.num_frames):
        index, values = sparse.frame(t)
        gmo_index = index[values["label"] == io.GMO]
        inst_index, inst_values = instances.frame(t)
        flow_index, flow_values = flows[t]
        # The GMO voxels of every task are exactly the task's instance voxels; align by index
        # anyway so a future label variant cannot silently mis-pair ids and voxels.
        ids = _lookup(gmo_index, inst_index, inst_values["instance"].astype(np.int64), 0)
        vectors = _lookup(gmo_index, flow_index, flow_values, 0.0)
        gmo.append(gmo_index)
        instance.append(ids)
        flow.append(vectors.astype(np.float32))
        if context is not None:
            c_index, c_values = context.frame(t)
            gso.append(c_index[c_values["label"] == io.GSO])
        else:
            gso.append(index[values["label"] == io.GSO])
    return OccupancyLayers(labels.index.grid, "ground truth", gmo, instance, flow, gso, context is not None)


def load_prediction(
    pred_dir: str | os.PathLike, sequence_id: str, grid: VoxelGrid, name: str = "forecast",
    sparse: io.SparseFrames | None = None,
) -> OccupancyLayers:
    """A stored forecast (``cam4docc.io.write_prediction``) as layers; its grid must be ``grid``.
    ``sparse``: the forecast as ``io.read_sparse_prediction`` read it already (not read again)."""
    sparse = io.read_sparse_prediction(pred_dir, sequence_id) if sparse is None else sparse
    if tuple(sparse.shape) != tuple(grid.shape):
        raise io.LabelFormatError(
            f"{io.predictions.prediction_path(pred_dir, sequence_id)}: forecast grid {tuple(sparse.shape)} "
            f"does not match the labels' grid {tuple(grid.shape)}"
        )
    gmo, instance, flow, gso = [], [], [], []
    for t in range(sparse.num_frames):
        index, values = sparse.frame(t)
        is_gmo = values["label"] == io.GMO
        gmo.append(index[is_gmo])
        gso.append(index[values["label"] == io.GSO])
        instance.append(values["instance"][is_gmo].astype(np.int64) if "instance" in values else None)
        if "flow" in values:
            vectors = np.asarray(values["flow"][is_gmo], dtype=np.float32)
            if not np.all(np.isfinite(vectors)):
                vectors = np.where(np.isfinite(vectors), vectors, 0.0).astype(np.float32)
            flow.append(vectors)
        else:
            flow.append(None)
    return OccupancyLayers(grid, name, gmo, instance, flow, gso, False)


def _lookup(query: np.ndarray, keys: np.ndarray, values: np.ndarray, fill) -> np.ndarray:
    """values[k] for each query equal to keys[k] (keys sorted, unique); ``fill`` elsewhere."""
    shape = (len(query),) + values.shape[1:]
    out = np.full(shape, fill, dtype=values.dtype)
    if len(keys) == 0 or len(query) == 0:
        return out
    position = np.clip(np.searchsorted(keys, query), 0, len(keys) - 1)
    found = keys[position] == query
    out[found] = values[position[found]]
    return out


# --------------------------------------------------------------------------- cameras
def resolve_dataroot(root: str | os.PathLike, dataroot: str) -> Path:
    """The folder camera paths are relative to: ``dataroot`` as given (absolute, or relative
    to the working directory), else relative to the built root."""
    path = Path(dataroot)
    if path.is_absolute() or path.is_dir():
        return path
    beside = Path(root) / path
    return beside if beside.is_dir() else path


def load_camera_images(paths: dict[str, Path], max_width: int = 480) -> dict[str, np.ndarray]:
    """channel -> uint8 H x W x 3 image, shrunk to at most ``max_width`` pixels wide.
    A missing or unreadable file raises FileNotFoundError / LabelFormatError naming it."""
    from PIL import Image

    images = {}
    for channel, path in paths.items():
        if not path.is_file():
            raise FileNotFoundError(f"camera image {path} ({channel}) not found; pass --no-cameras to skip cameras")
        try:
            with Image.open(path) as image:
                image = image.convert("RGB")
                image.thumbnail((max_width, max_width * 4))
                images[channel] = np.asarray(image)
        except OSError as error:
            raise io.LabelFormatError(f"camera image {path} ({channel}): cannot read: {error}") from error
    return images


def camera_paths(root: str | os.PathLike, index: io.DatasetIndex, meta: io.SequenceMeta, t: int) -> dict[str, Path]:
    """Camera channel -> image file of frame ``t`` of a sequence ({} when it has no frame t).
    A stored path must be relative to the dataroot (``io.paths.safe_child``): an absolute or
    ``..`` path in a sequence's JSON is refused naming the sequence, never read."""
    base = resolve_dataroot(root, index.dataroot)
    frame = next((f for f in meta.frames if f.t == t), None)
    if frame is None:
        return {}
    return {camera.channel: safe_child(base, camera.path, f"sequence {meta.sequence_id} (its .json), frame t={t}: "
                                       f"{camera.channel} file") for camera in frame.cameras}
