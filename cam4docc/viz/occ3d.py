"""Pictures of Occ3D-nuScenes semantic forecasts: the top label of every voxel column, seen from
above, for the ground truth and each method at the reported horizons (1 / 2 / 3 s).

Image convention as ``viz.bev``: x to the right, y up (forward is up), one pixel per 0.4 m column;
each step is drawn in its own future frame, as the protocol scores it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cam4docc import occ3d
from cam4docc.io.atomic import atomic_path
from cam4docc.viz.bev import to_image

#: RGB (0..255) of each of the 18 labels: the movable classes saturated, the ground and
#: structures muted, free white.
LABEL_COLOURS = np.array([
    (0, 0, 0), (255, 120, 50), (255, 192, 203), (255, 255, 0), (0, 150, 245), (0, 255, 255),  # others .. constr.
    (200, 180, 0), (255, 0, 0), (255, 240, 150), (135, 60, 0), (160, 32, 240),  # motorcycle .. truck
    (255, 0, 255), (139, 137, 137), (75, 0, 75), (150, 240, 80), (213, 213, 213), (0, 175, 0),  # ground .. veg.
    (255, 255, 255),  # free
], np.uint8)


def top_labels(labels: np.ndarray) -> np.ndarray:
    """``X x Y x Z`` labels 0..17 -> ``X x Y`` uint8: the label of the highest voxel that is not
    free in each column (free where the column is empty)."""
    occupied = labels != occ3d.FREE
    highest = labels.shape[2] - 1 - np.argmax(occupied[..., ::-1], axis=2)  # top occupied z index
    top = np.take_along_axis(labels, highest[..., None], axis=2)[..., 0]
    return np.where(occupied.any(axis=2), top, occ3d.FREE).astype(np.uint8)


def forecast_figure(truth: np.ndarray, forecasts: dict[str, np.ndarray], path: str | Path, title: str = "",
                    steps: tuple[int, ...] = tuple(occ3d.REPORTED_STEPS)) -> Path:
    """A PNG at ``path``: one row for ``truth`` and one per forecast (each ``Nf x X x Y x Z``
    labels), one column per future step index in ``steps`` (default 1, 3, 5: 1 / 2 / 3 s);
    a legend of the labels drawn. Returns ``path``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    rows = {"ground truth": truth, **forecasts}
    figure = Figure(figsize=(2.6 * len(steps) + 1.8, 2.6 * len(rows) + 0.4), dpi=90)
    FigureCanvasAgg(figure)
    axes = figure.subplots(len(rows), len(steps), squeeze=False)
    shown = set()
    for row, (name, labels) in enumerate(rows.items()):
        for column, step in enumerate(steps):
            top = top_labels(labels[step])
            shown.update(np.unique(top).tolist())
            axes[row, column].imshow(to_image(LABEL_COLOURS[top]), interpolation="nearest")
            axes[row, column].set_title(f"{name}, {(step + 1) * occ3d.FRAME_INTERVAL:g} s", fontsize=8)
            axes[row, column].set_axis_off()
    handles = [Patch(color=LABEL_COLOURS[c] / 255.0, label=occ3d.CLASS_NAMES[c]) for c in sorted(shown)
               if c != occ3d.FREE]
    figure.legend(handles=handles, loc="center right", fontsize=7, frameon=False)
    if title:
        figure.suptitle(title, fontsize=9)
    figure.tight_layout(rect=(0, 0, 1 - 1.7 / figure.get_figwidth(), 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png")
    return path
