"""Camera images -> model input: resize, crop, normalise, with the intrinsics kept exact."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from cam4docc.data.config import DataError


@dataclasses.dataclass(frozen=True)
class ImageTransform:
    """Resize a ``source`` (H, W) image to ``resized`` (H, W), then crop the ``size`` (H, W)
    window whose top-left corner is ``offset`` = (x0, y0) pixels of the resized image
    (a window reaching outside is padded with black)."""

    source: tuple[int, int]
    resized: tuple[int, int]
    offset: tuple[int, int]
    size: tuple[int, int]

    def intrinsic_matrix(self) -> np.ndarray:
        """3 x 3 matrix ``A`` with ``K_out = A @ K_source``.

        Pixel coordinates follow OpenCV / nuScenes (pixel centres at integers); a resize by
        ``s`` then maps u -> s (u + 0.5) - 0.5, exactly what PIL's resampling does, and the
        crop subtracts the offset."""
        sy, sx = self.resized[0] / self.source[0], self.resized[1] / self.source[1]
        x0, y0 = self.offset
        return np.array(
            [[sx, 0.0, 0.5 * (sx - 1.0) - x0], [0.0, sy, 0.5 * (sy - 1.0) - y0], [0.0, 0.0, 1.0]]
        )


def choose_transform(
    source: tuple[int, int], size: tuple[int, int], rng: np.random.Generator | None, jitter: tuple[float, float]
) -> ImageTransform:
    """The resize/crop that maps a ``source`` (H, W) image to ``size`` (H, W).

    ``rng=None``: deterministic (cover the output, centre horizontally, keep the bottom).
    Otherwise the scale is jittered by ``1 + U(jitter)`` and the horizontal offset drawn
    uniformly over the valid range."""
    (src_h, src_w), (out_h, out_w) = source, size
    scale = max(out_h / src_h, out_w / src_w)
    if rng is not None:
        scale *= 1.0 + rng.uniform(*jitter)
    new_h, new_w = max(1, int(round(src_h * scale))), max(1, int(round(src_w * scale)))
    y0 = new_h - out_h  # keep the bottom rows (negative: pad the top)
    if rng is not None and new_w > out_w:
        x0 = int(rng.integers(0, new_w - out_w + 1))
    else:
        x0 = (new_w - out_w) // 2
    return ImageTransform(source=(src_h, src_w), resized=(new_h, new_w), offset=(x0, y0), size=(out_h, out_w))


def load_image(path: str | Path, expected: tuple[int, int] | None = None) -> Image.Image:
    """Open an RGB image; ``expected`` (H, W) is checked against the file."""
    path = Path(path)
    try:
        image = Image.open(path)
        image.load()
    except FileNotFoundError:
        raise DataError(f"{path}: camera image not found (is data.dataroot right?)") from None
    except OSError as error:
        raise DataError(f"{path}: cannot read camera image: {error}") from error
    if expected is not None and (image.height, image.width) != tuple(expected):
        raise DataError(
            f"{path}: image is {image.height} x {image.width}, metadata says {expected[0]} x {expected[1]}"
        )
    return image.convert("RGB")


def apply_transform(
    image: Image.Image, transform: ImageTransform, mean: tuple[float, ...], std: tuple[float, ...]
) -> torch.Tensor:
    """PIL image -> normalised float32 tensor ``3 x H x W`` ((rgb / 255 - mean) / std)."""
    new_h, new_w = transform.resized
    out_h, out_w = transform.size
    x0, y0 = transform.offset
    resized = image.resize((new_w, new_h), Image.BILINEAR)
    cropped = resized.crop((x0, y0, x0 + out_w, y0 + out_h))  # PIL pads outside with black
    array = torch.from_numpy(np.asarray(cropped, dtype=np.float32).copy()).permute(2, 0, 1) / 255.0
    mean_t = torch.tensor(mean, dtype=torch.float32).view(3, 1, 1)
    std_t = torch.tensor(std, dtype=torch.float32).view(3, 1, 1)
    return (array - mean_t) / std_t
