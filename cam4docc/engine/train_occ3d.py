"""Training and forecasting of the Occ3D occupancy-input forecaster (``models.occ3d_forecaster``)
on a built Occ3D root, on the CPU or a GPU.

``train_forecaster(root, minutes, ...)`` draws (window, future step) pairs of the root's windows at
random and minimises the cross-entropy of the 18 labels on random ``crop`` x ``crop`` cell patches
(the network is convolutional: a patch costs a fraction of the whole grid), with AdamW, until its
time is spent; it returns the model and a log (steps, losses, seconds). The inputs of a window
are formed once and kept while the ``cache`` windows last drawn are (forming them moves 5 frames
into each of 6 future frames). ``write_forecasts(model, root, out, split)`` writes one
``io.occ3d.write_forecast`` file per window, for ``cam4docc eval --protocol occ3d --pred``;
``write_base_forecasts`` the same of the base alone (the untrained forecaster's).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from cam4docc import occ3d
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


def label_weights(root, sequences: list[str], offset: float = 1.2) -> np.ndarray:
    """18 float32 cross-entropy weights, ``1 / ln(offset + f_c)`` of each label's share f_c of the
    voxels of the windows' future frames (ENet's class balancing, whose offset is 1.02): with
    offset 1.2 a rare class weighs up to 5.5, the free voxels (f ~ 0.9) 1.35."""
    counts = np.zeros(occ3d.NUM_LABELS, np.int64)
    for token in dict.fromkeys(t for sid in sequences for t in root.frame_tokens(sid)[root.num_past:]):
        counts += np.bincount(root.frame(token).semantics.ravel(), minlength=occ3d.NUM_LABELS)
    return (1.0 / np.log(offset + counts / max(counts.sum(), 1))).astype(np.float32)


def _crop_corner(item: dict, crop: int, rng: np.random.Generator, object_share: float) -> tuple[int, int]:
    """The lower corner of a ``crop`` x ``crop`` cell patch: with probability ``object_share``
    one centred (as far as the grid allows) on a random movable-class voxel of the target or
    the base, else uniform."""
    size = item["base"].shape[:2]
    if rng.random() < object_share:
        movable = np.isin(item["target"], occ3d.MOVABLE_CLASSES) | np.isin(item["base"], occ3d.MOVABLE_CLASSES)
        cells = np.argwhere(movable.any(axis=2))
        if len(cells):
            cx, cy = cells[int(rng.integers(len(cells)))]
            return tuple(int(np.clip(c - crop // 2, 0, n - crop)) for c, n in zip((cx, cy), size))
    return tuple(int(rng.integers(0, n - crop + 1)) for n in size)


def train_forecaster(root, minutes: float = 3.0, split: str | None = None, crop: int = 96, lr: float = 2e-3,
                     seed: int = 0, cache: int = 8, max_steps: int | None = None, device: str = "cpu",
                     balance_offset: float | None = 1.2, object_share: float = 0.5,
                     **model_options) -> tuple[Occ3DForecaster, dict]:
    """Train an ``Occ3DForecaster`` on the windows of ``split`` (None: all) of ``root`` (an
    ``Occ3DRoot``) for ``minutes`` of wall time (or ``max_steps``); returns (model, log).
    ``balance_offset``: weigh the cross-entropy by ``label_weights`` of that offset (None: no
    weights); ``object_share``: the share of crops centred on a movable object (``_crop_corner``).
    The defaults are the best of those measured on an unseen synthetic world (docs/occ3d.md)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = Occ3DForecaster(num_frames=root.num_past + 1, **model_options).to(device)
    optimiser = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01)
    sequences = root.sequences(split)
    weights = None if balance_offset is None else torch.from_numpy(label_weights(root, sequences, balance_offset)).to(
        device)
    kept: OrderedDict[str, list] = OrderedDict()
    losses, started = [], time.perf_counter()
    model.train()
    while (time.perf_counter() - started < 60 * minutes) and (max_steps is None or len(losses) < max_steps):
        sid = sequences[int(rng.integers(len(sequences)))]
        if sid not in kept:
            kept[sid] = window_inputs(root, sid, base=model.options["base"])
            if len(kept) > cache:
                kept.popitem(last=False)
        item = kept[sid][int(rng.integers(len(kept[sid])))]
        x0, y0 = _crop_corner(item, crop, rng, object_share)
        frames, base, horizon, target = _tensors(item, device, (slice(x0, x0 + crop), slice(y0, y0 + crop)))
        loss = F.cross_entropy(model(frames, base, horizon), target, weight=weights)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    return model, {"steps": len(losses), "losses": losses, "seconds": round(time.perf_counter() - started, 1),
                   "windows": len(sequences), "crop": crop, "lr": lr, "seed": seed, "balance_offset": balance_offset,
                   "object_share": object_share}


@torch.no_grad()
def forecast_window(model: Occ3DForecaster, root, sequence_id: str, device: str = "cpu") -> np.ndarray:
    """The model's forecast of one window: ``Nf x X x Y x Z`` uint8 labels, each step in its own frame."""
    model.eval()
    steps = []
    for item in window_inputs(root, sequence_id, with_target=False, base=model.options["base"]):
        frames, base, horizon, _ = _tensors(item, device)
        steps.append(model(frames, base, horizon).argmax(1)[0].to(torch.uint8).cpu().numpy())
    return np.stack(steps)


def write_forecasts(model: Occ3DForecaster, root, out, split: str | None = "val", device: str = "cpu") -> int:
    """Write the forecasts of every window of ``split`` into ``out``; returns how many."""
    return _write_each(root, out, split, lambda sid: forecast_window(model, root, sid, device))


def write_base_forecasts(root, out, split: str | None = "val", base: str = "extrapolated") -> int:
    """Write the base forecast of kind ``base`` (``data.occ3d.window_inputs``: what an untrained
    forecaster forecasts; ``extrapolated`` uses the input occupancy alone) of every window of
    ``split`` into ``out``; returns how many."""
    return _write_each(root, out, split, lambda sid: np.stack(
        [item["base"] for item in window_inputs(root, sid, with_target=False, base=base)]))


def _write_each(root, out, split: str | None, forecast) -> int:
    """``forecast(sequence_id)`` (``Nf x X x Y x Z``) of every window of ``split``, written into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sequences = root.sequences(split)
    for sid in sequences:
        write_forecast(forecast_path(out, sid), forecast(sid))
    return len(sequences)
