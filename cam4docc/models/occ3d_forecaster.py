"""``Occ3DForecaster``: a compact occupancy-input forecaster for the Occ3D protocol.

For one future step it reads the ``data.occ3d.window_inputs`` of that step (the 5 input frames'
ground-truth labels moved into the future frame, the unmoved present, the base forecast and the
horizon) and returns logits of the 18 labels in the future frame. Each voxel id is embedded
(``embed`` channels), the Z layers of every frame are folded into channels (a BEV network, as
OccWorld's tokenizer folds Z), a 2D U-Net of ``levels`` down / up stages with skips works at
200 x 200, 100 x 100, 50 x 50 (, 25 x 25) cells (0.4, 0.8, 1.6 (, 3.2) m; its receptive field
about 35 cells = 14 m with 2 levels, 75 cells = 30 m with 3), and a 1 x 1 head unfolds Z x 18
logits. The head
adds its output to ``base_weight`` x one-hot of the base forecast (``base``: ``extrapolated``,
the present's objects moved on at the velocity they showed since the frame before, or
``static``, the present as it stands; ``data.occ3d.window_inputs``), and starts at zero: an
untrained network forecasts the base, and training learns what to change (the motion of the
things the input frames show moving, the voxels no frame covers).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from cam4docc import occ3d
from cam4docc.data.occ3d import BASES, NUM_INPUT_IDS


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Occ3DForecaster(nn.Module):
    """``forward(frames, base, horizon)``: ``frames`` B x F x X x Y x Z long ids 0..18 (F = Np + 1),
    ``base`` B x X x Y x Z long labels 0..17, ``horizon`` B float seconds -> logits
    B x 18 x X x Y x Z."""

    def __init__(self, num_frames: int = occ3d.NUM_PAST + 1, depth: int = occ3d.SHAPE[2], embed: int = 4,
                 width: int = 32, base_weight: float = 4.0, levels: int = 2, base: str = "extrapolated"):
        super().__init__()
        if base not in BASES:
            raise ValueError(f"base {base!r}: expected one of {', '.join(BASES)}")
        #: The constructor's arguments (what rebuilds the model for a saved state dict, ``zoo.occ3d``);
        #: ``base``: the kind of base forecast its inputs carry (``data.occ3d.window_inputs``).
        self.options = {"num_frames": num_frames, "depth": depth, "embed": embed, "width": width,
                        "base_weight": float(base_weight), "levels": levels, "base": base}
        self.depth, self.labels, self.levels = depth, occ3d.NUM_LABELS, levels
        channels = [width * min(2 ** i, 4) for i in range(levels + 1)]  # level i: 0.4 * 2^i m cells
        self.embed = nn.Embedding(NUM_INPUT_IDS, embed)
        self.stem = nn.Sequential(nn.Conv2d(num_frames * depth * embed + 1, width, 1, bias=False),
                                  nn.BatchNorm2d(width), nn.ReLU(inplace=True))
        self.level0 = _block(width, width)
        for i in range(1, levels + 1):
            self.add_module(f"level{i}", _block(channels[i - 1], channels[i], stride=2))
        for i in range(levels - 1, -1, -1):
            self.add_module(f"up{i}", _block(channels[i + 1] + channels[i], channels[i]))
        self.head = nn.Conv2d(width, depth * self.labels, 1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.base_weight = nn.Parameter(torch.tensor(float(base_weight)))

    def forward(self, frames: torch.Tensor, base: torch.Tensor, horizon: torch.Tensor) -> torch.Tensor:
        b, f, x, y, z = frames.shape
        features = self.embed(frames)  # B F X Y Z E
        features = features.permute(0, 1, 4, 5, 2, 3).reshape(b, -1, x, y)  # (F, Z, E) folded
        features = torch.cat([features, horizon.view(b, 1, 1, 1).expand(b, 1, x, y).to(features.dtype)], 1)
        skips = [self.level0(self.stem(features))]
        for i in range(1, self.levels + 1):
            skips.append(getattr(self, f"level{i}")(skips[-1]))
        up = skips[-1]
        for i in range(self.levels - 1, -1, -1):
            up = getattr(self, f"up{i}")(torch.cat([F.interpolate(up, size=skips[i].shape[-2:]), skips[i]], 1))
        change = self.head(up).view(b, z, self.labels, x, y).permute(0, 2, 3, 4, 1)  # B 18 X Y Z
        prior = F.one_hot(base, self.labels).permute(0, 4, 1, 2, 3).to(change.dtype)
        return change + self.base_weight * prior
