"""The 4D viewer: one self-contained HTML file per call, ground truth beside forecasts in 3D.

The page holds plotly.js (the copy the ``plotly`` Python package ships), the viewer script
(``viewer.js``) and the sequences as JSON, so it opens offline from disk. It shows per sequence
the ground truth and a forecast side by side in 3D with one camera, a time slider with play
over t = 0..Nf, flow arrows and instance colours (toggles), the six camera images of the
present frame, and a legend: sequence, task, method and the sequence's IoU per step.
Colours are the PNG figures' (``cam4docc.viz.bev``): GMO in the time map's colour of t (dark
grey at t = 0), GSO grey by height, motion arrows red.

Large frames are merged into cubes (``cam4docc.viz.blocks``), so a full 512 x 512 x 40
sequence stays responsive; docs/viz.md gives its file size and time to first render::

    from cam4docc.viz.html import ViewerConfig, write_html
    write_html("built/", ["scene-0061_0003"], "viewer.html", forecasts={"OCFNet": "pred/"})
"""

from __future__ import annotations

import base64
import dataclasses
import io as _io
import json
import os
from html import escape
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from cam4docc import io
from cam4docc.io.atomic import atomic_write_text
from cam4docc.metrics.counts import iou_from_counts, occupancy_counts, to_percent
from cam4docc.tasks import CLASS_NAMES, get_task
from cam4docc.viz.bev import GSO_GREY_HIGH, GSO_GREY_LOW, GSO_GREY_SPAN, instance_groups, motion_arrows, time_colours
from cam4docc.viz.blocks import MergedFrames, merge_frames
from cam4docc.viz.figure import ARROW_COLOUR
from cam4docc.viz.scene import (
    CAMERA_LAYOUT,
    OccupancyLayers,
    camera_paths,
    load_camera_images,
    load_ground_truth,
    load_prediction,
)

#: The colour of GMO at the present frame t = 0 (as in the GIF frames).
PRESENT_COLOUR = (0.2, 0.2, 0.2)
#: Instance colours, cycled by id (matplotlib's tab20).
INSTANCE_COLORMAP = "tab20"


@dataclasses.dataclass
class ViewerConfig:
    """What the viewer shows. Budgets count cubes shown at once per frame and layer."""

    task: int = 1
    gmo_budget: int = 30000
    gso_budget: int = 60000
    cameras: bool = True
    camera_width: int = 400  # pixels; the images are re-encoded as JPEG at this width
    min_motion: float = 0.3  # metres per frame: slower objects get no arrow
    seconds_per_frame: float = 0.8  # the play button's pace


def _hex(rgb) -> str:
    return "#" + "".join(f"{int(round(float(c) * 255)):02x}" for c in rgb[:3])


def _b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")


def cubes_payload(merged: MergedFrames, values: np.ndarray | None, value_type: str) -> dict[str, Any]:
    """JSON of merged cubes: indices as little-endian uint16 N x 3, the per-frame masks as packed
    bits (T rows of ceil(N / 8) bytes), the per-cube values as ``value_type`` (uint8 | uint16)."""
    payload = {"size": merged.size, "count": len(merged.cubes), "sampled": merged.sampled,
               "cubes": _b64(merged.cubes.astype("<u2")), "shown": _b64(np.packbits(merged.shown, axis=1))}
    if values is not None:
        payload |= {"values": _b64(values.astype("<u2" if value_type == "uint16" else "u1")), "value_type": value_type}
    return payload


def gso_greys(merged: MergedFrames, grid) -> np.ndarray:
    """uint8 ``N``: the grey of each GSO cube by its height above the ground (the 10th percentile
    of cube heights), as the BEV figures grey their columns."""
    if len(merged.cubes) == 0:
        return np.zeros(0, np.uint8)
    z = merged.centres(grid)[:, 2]
    fraction = np.clip((z - np.percentile(z, 10)) / GSO_GREY_SPAN, 0.0, 1.0)
    return np.round(GSO_GREY_LOW + (GSO_GREY_HIGH - GSO_GREY_LOW) * fraction).astype(np.uint8)


def arrows_3d(layers: OccupancyLayers, t: int, min_motion: float) -> list[list[float]]:
    """Motion arrows of frame t, rows (tail x, y, z, head x, y, z) in metres: the BEV arrows of
    ``motion_arrows`` drawn 0.3 m above the top of their object."""
    arrows, groups = motion_arrows(layers, t, min_motion, with_groups=True)
    if not len(arrows):
        return []
    ids = instance_groups(layers, t)
    top = layers.grid.flat_to_centre(layers.gmo[t])[:, 2]
    heights = [float(top[ids == group].max()) + 0.3 for group in groups.tolist()]
    rows = [[a[0], a[1], z, a[0] + a[2], a[1] + a[3], z] for a, z in zip(arrows.tolist(), heights)]
    return np.round(np.array(rows), 2).tolist()


def layer_payload(layers: OccupancyLayers, config: ViewerConfig) -> dict[str, Any]:
    """JSON of one layer (ground truth or a forecast) over t = 0..Nf."""
    grid, frames = layers.grid, range(layers.num_frames)
    gmo = merge_frames(layers.gmo, grid, config.gmo_budget, [instance_groups(layers, t) for t in frames])
    gso = merge_frames(layers.gso, grid, config.gso_budget)
    has_flow = all(flow is not None for flow in layers.flow)
    return {
        "name": layers.name,
        "gso_is_context": layers.gso_is_context,
        "gmo": cubes_payload(gmo, gmo.values % 65536, "uint16"),
        "gso": cubes_payload(gso, gso_greys(gso, grid), "uint8"),
        "arrows": [arrows_3d(layers, t, config.min_motion) for t in frames] if has_flow else None,
    }


def sequence_iou(gt: io.SparseFrames, pred: io.SparseFrames, task: int) -> dict:
    """The forecast ``pred``'s IoU (percent, None = undefined) per class name and step t = 0..Nf,
    against the task's labels ``gt`` (payload ``label``), as ``cam4docc eval`` counts them."""
    classes = get_task(task).classes
    counts = occupancy_counts(gt, pred, classes)
    return {CLASS_NAMES[c]: [to_percent(v) for v in row] for c, row in zip(classes, iou_from_counts(*counts))}


def camera_payload(root: str | os.PathLike, index: io.DatasetIndex, meta: io.SequenceMeta,
                   width: int) -> list[list[str]]:
    """[channel, JPEG data URI] of the present frame's cameras, in the figures' layout order."""
    from PIL import Image

    images = load_camera_images(camera_paths(root, index, meta, 0), max_width=width)
    shown = []
    for channel in [c for row in CAMERA_LAYOUT for c in row] + sorted(set(images) - set(sum(CAMERA_LAYOUT, ()))):
        if channel in images:
            buffer = _io.BytesIO()
            Image.fromarray(images[channel]).save(buffer, format="JPEG", quality=80)
            shown.append([channel, "data:image/jpeg;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")])
    return shown


def sequence_payload(root: str | os.PathLike, sequence_id: str, forecasts: Mapping[str, str | os.PathLike],
                     config: ViewerConfig) -> dict[str, Any]:
    """JSON of one sequence: its ground truth, each forecast (name -> folder) with its IoU per
    step, the colours, and the present frame's camera images."""
    index, meta = io.read_index(root), io.read_meta(root, sequence_id)
    gt = load_ground_truth(root, sequence_id, config.task)
    layers = [layer_payload(gt, config)]
    labels = io.SequenceLabels(root, sequence_id).sparse_labels(config.task) if forecasts else None
    for name, folder in forecasts.items():
        sparse = io.read_sparse_prediction(folder, sequence_id)  # (read once: the layers and the IoU)
        pred = load_prediction(folder, sequence_id, gt.grid, name, sparse)
        if pred.num_frames != gt.num_frames:
            raise io.LabelFormatError(f"{io.predictions.prediction_path(folder, sequence_id)}: {pred.num_frames} "
                                      f"frames, the labels have {gt.num_frames} (t = 0..Nf)")
        layers.append(layer_payload(pred, config) | {"iou": sequence_iou(labels, sparse, config.task)})
    grid = gt.grid
    return {
        "id": sequence_id, "scene": meta.scene_name, "source": f"{index.source} {index.version}",
        "task": config.task, "task_title": get_task(config.task).heading, "frame_interval": index.frame_interval,
        "grid": {"lower": list(grid.lower), "upper": list(grid.upper), "voxel": grid.voxel_size},
        "num_frames": gt.num_frames, "layers": layers,
        "colours": {"time": [_hex(PRESENT_COLOUR)] + [_hex(c) for c in time_colours(gt.num_frames - 1)],
                    "instances": _instance_colours(), "arrow": ARROW_COLOUR,
                    "gso": [_hex([GSO_GREY_LOW / 255] * 3), _hex([GSO_GREY_HIGH / 255] * 3)]},
        "cameras": camera_payload(root, index, meta, config.camera_width) if config.cameras else [],
        "seconds_per_frame": config.seconds_per_frame,
    }


def _instance_colours() -> list[str]:
    from matplotlib import colormaps

    cmap = colormaps[INSTANCE_COLORMAP]
    return [_hex(cmap(i)) for i in range(cmap.N)]


def viewer_page(sequences: list[dict[str, Any]], title: str, before: str = "", after: str = "") -> str:
    """The HTML text of the viewer for sequence payloads (``sequence_payload``), with the HTML
    ``before`` and ``after`` it (the demo's report; without ``before``, a title)."""
    from plotly.offline import get_plotlyjs

    assets = resources.files("cam4docc.viz")
    data = json.dumps({"title": title, "sequences": sequences}, separators=(",", ":")).replace("</", "<\\/")
    return "\n".join([
        "<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{escape(title)}</title>", f"<style>{assets.joinpath('viewer.css').read_text()}</style>", "</head>",
        "<body>", before or f"<h1>{escape(title)}</h1>", '<div id="viewer"></div>', after,
        f"<script>{get_plotlyjs()}</script>",
        f'<script type="application/json" id="cam4docc-data">{data}</script>',
        f"<script>{assets.joinpath('viewer.js').read_text()}</script>", "</body>", "</html>", "",
    ])


def write_html(root: str | os.PathLike, sequence_ids: list[str], out: str | os.PathLike,
               forecasts: Mapping[str, str | os.PathLike] | None = None, config: ViewerConfig | None = None,
               title: str | None = None) -> Path:
    """Write the viewer of ``sequence_ids`` of a built root (and each forecast, name -> prediction
    folder) to ``out``, atomically. Returns its path."""
    config = config or ViewerConfig()
    sequences = [sequence_payload(root, sequence_id, forecasts or {}, config) for sequence_id in sequence_ids]
    title = title or f"Cam4DOcc viewer: {', '.join(sequence_ids)} (task {config.task})"
    atomic_write_text(out, viewer_page(sequences, title))
    return Path(out)


def write_report(out: str | os.PathLike, report_markdown: str, root: str | os.PathLike,
                 entries: list[tuple[str, int, Mapping[str, str | os.PathLike]]], title: str,
                 config: ViewerConfig | None = None, viewer_before: str = "## Figures") -> Path:
    """A report as one page: ``report_markdown`` (tables, relative image links) as HTML with the
    viewer of ``entries``, each (sequence id, task, forecasts: name -> prediction folder), placed
    before the heading line ``viewer_before`` (at the end when there is none)."""
    from markdown import markdown

    config = config or ViewerConfig()
    sequences = [sequence_payload(root, sequence_id, forecasts, dataclasses.replace(config, task=task))
                 for sequence_id, task, forecasts in entries]
    head, heading, tail = report_markdown.partition(f"\n{viewer_before}\n")
    before = markdown(head, extensions=["tables"])
    if sequences:
        before += "\n<h2>4D viewer</h2>\n<p>Ground truth beside each forecast of the figured sequences: choose " \
                  "the sequence and forecast, step or play through time, turn the views (docs/viz.md).</p>"
    after = markdown(heading + tail, extensions=["tables"]) if heading else ""
    atomic_write_text(out, viewer_page(sequences, title, before, after))
    return Path(out)
