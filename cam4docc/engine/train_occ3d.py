"""Training and forecasting of the Occ3D occupancy-input forecaster (``models.occ3d_forecaster``)
on a built Occ3D root, on the CPU or a GPU.

``train_forecaster(root, minutes, ...)`` draws (window, future step) pairs of the root's windows at
random and minimises the cross-entropy of the 18 labels on random ``crop`` x ``crop`` cell patches
(the network is convolutional: a patch costs a fraction of the whole grid), with AdamW, until its
time is spent; it returns the model and a log (steps, losses, seconds). The inputs of a window
are formed once and kept while the ``cache`` windows last drawn are (forming them moves 5 frames
into each of 6 future frames). ``write_forecasts(model, root, out, split)`` writes one
``io.occ3d.write_forecast`` file per window, for ``cam4docc eval --protocol occ3d --pred``.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from cam4docc.data.occ3d import window_inputs
from cam4docc.io.occ3d import forecast_path, write_forecast
from cam4docc.models.occ3d_forecaster import Occ3DForecaster


def _tensors(item: dict, device, crop: tuple[slice, slice] | None = None) -> tuple[torch.Tensor, ...]:
    window = crop or (slice(None), slice(None))
    frames = torch.from_numpy(np.ascontiguousarray(item["frames"][:, window[0], window[1]])).long()[None]
    base = torch.from_numpy(np.ascontiguousarray(item["base"][window])).long()[None]
    horizon = torch.tensor([item["horizon"]], dtype=torch.float32)
    target = torch.from_numpy(np.ascontiguousarray(item["target"][window])).long()[None] if "target" in item else None
    return frames.to(device), base.to(device), horizon.to(device), None if target is None else target.to(device)


def train_forecaster(root, minutes: float = 3.0, split: str | None = None, crop: int = 96, lr: float = 2e-3,
                     seed: int = 0, cache: int = 8, max_steps: int | None = None, device: str = "cpu",
                     **model_options) -> tuple[Occ3DForecaster, dict]:
    """Train an ``Occ3DForecaster`` on the windows of ``split`` (None: all) of ``root`` (an
    ``Occ3DRoot``) for ``minutes`` of wall time (or ``max_steps``); returns (model, log)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = Occ3DForecaster(num_frames=root.num_past + 1, **model_options).to(device)
    optimiser = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01)
    sequences = root.sequences(split)
    kept: OrderedDict[str, list] = OrderedDict()
    losses, started = [], time.perf_counter()
    model.train()
    while (time.perf_counter() - started < 60 * minutes) and (max_steps is None or len(losses) < max_steps):
        sid = sequences[int(rng.integers(len(sequences)))]
        if sid not in kept:
            kept[sid] = window_inputs(root, sid)
            if len(kept) > cache:
                kept.popitem(last=False)
        item = kept[sid][int(rng.integers(len(kept[sid])))]
        x0, y0 = (int(rng.integers(0, n - crop + 1)) for n in item["base"].shape[:2])
        frames, base, horizon, target = _tensors(item, device, (slice(x0, x0 + crop), slice(y0, y0 + crop)))
        loss = F.cross_entropy(model(frames, base, horizon), target)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    return model, {"steps": len(losses), "losses": losses, "seconds": round(time.perf_counter() - started, 1),
                   "windows": len(sequences), "crop": crop, "lr": lr, "seed": seed}


@torch.no_grad()
def forecast_window(model: Occ3DForecaster, root, sequence_id: str, device: str = "cpu") -> np.ndarray:
    """The model's forecast of one window: ``Nf x X x Y x Z`` uint8 labels, each step in its own frame."""
    model.eval()
    steps = []
    for item in window_inputs(root, sequence_id, with_target=False):
        frames, base, horizon, _ = _tensors(item, device)
        steps.append(model(frames, base, horizon).argmax(1)[0].to(torch.uint8).cpu().numpy())
    return np.stack(steps)


def write_forecasts(model: Occ3DForecaster, root, out, split: str | None = "val", device: str = "cpu") -> int:
    """Write the forecasts of every window of ``split`` into ``out``; returns how many."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sequences = root.sequences(split)
    for sid in sequences:
        write_forecast(forecast_path(out, sid), forecast_window(model, root, sid, device))
    return len(sequences)
