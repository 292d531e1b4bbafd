"""Draws docs/figures/fine_mapping.png: a dense ground plane moved into frames turned by 10 and
30 degrees, forward (each voxel centre moved and binned: the old way) and by inverse mapping
(each present voxel takes the source voxel under its centre: ``cam4docc.io.fine``), and prints
the share of the plane's cells each leaves empty for 3, 10, 20 and 30 degrees.

    python docs/figures/fine_mapping.py
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cam4docc import geometry  # noqa: E402
from cam4docc.io.fine import resample_to_present  # noqa: E402

GRID = geometry.VoxelGrid((-4.0, -4.0, -1.0), (4.0, 4.0, 1.0), 0.2)  # 40 x 40 x 10
PLANE = np.flatnonzero(np.isin(np.arange(GRID.num_voxels) % GRID.shape[2], [1]))  # every voxel at z index 1


def move(yaw_degrees: float) -> np.ndarray:
    return geometry.make_transform(geometry.yaw_to_matrix(np.radians(yaw_degrees)), [0.137, -0.071, 0.0])


def forward(transform: np.ndarray) -> np.ndarray:
    """The plane's occupied cells (X x Y bool) when each voxel centre is moved and binned."""
    index = GRID.point_to_index(geometry.transform_points(transform, GRID.flat_to_centre(PLANE)))
    index = index[GRID.in_range(index)]
    image = np.zeros(GRID.shape[:2], bool)
    image[index[:, 0], index[:, 1]] = True
    return image


def inverse(transform: np.ndarray) -> np.ndarray:
    present, _ = resample_to_present(GRID, GRID, PLANE, transform)
    index = GRID.unflatten(present)
    image = np.zeros(GRID.shape[:2], bool)
    image[index[:, 0], index[:, 1]] = True
    return image


def holes(image: np.ndarray, transform: np.ndarray) -> int:
    """Empty cells whose centre comes from inside the source plane (1 voxel clear of its edge)."""
    ij = np.stack(np.meshgrid(np.arange(GRID.shape[0]), np.arange(GRID.shape[1]), [1], indexing="ij"), -1)
    back = GRID.point_to_index(geometry.transform_points(geometry.invert_transform(transform),
                                                         GRID.index_to_centre(ij.reshape(-1, 3))))
    inside = np.all((back[:, :2] >= 1) & (back[:, :2] < np.asarray(GRID.shape[:2]) - 1), axis=1)
    return int(np.sum(inside & ~image.reshape(-1)))


def main() -> None:
    figure, axes = plt.subplots(2, 2, figsize=(6.0, 6.2), dpi=80)
    for row, yaw in enumerate((10.0, 30.0)):
        transform = move(yaw)
        for column, (title, image) in enumerate((("before: forward mapping", forward(transform)),
                                                  ("after: inverse mapping", inverse(transform)))):
            ax = axes[row, column]
            ax.imshow(image.T, origin="lower", cmap="Blues", vmin=0, vmax=1.4, interpolation="nearest")
            ax.set_title(f"{title}\nturned {yaw:g} deg: {holes(image, transform)} holes", fontsize=8)
            ax.set_xticks([]), ax.set_yticks([])
    figure.suptitle("a dense ground plane (40 x 40 voxels of 0.2 m) moved into the present frame", fontsize=9)
    figure.tight_layout()
    for yaw in (3.0, 10.0, 20.0, 30.0):  # the share of the plane's cells that forward mapping leaves empty
        transform = move(yaw)
        cells = holes(np.zeros(GRID.shape[:2], bool), transform)
        print(f"turned {yaw:g} deg: forward {100 * holes(forward(transform), transform) / cells:.1f} % empty, "
              f"inverse {100 * holes(inverse(transform), transform) / cells:.1f} %")
    out = Path(__file__).with_suffix(".png")
    figure.savefig(out)
    print(f"wrote {out} ({out.stat().st_size // 1024} KB)")


if __name__ == "__main__":
    main()
