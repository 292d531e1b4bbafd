"""Model inputs from built sequences: ``OccupancyDataset`` (one sequence per item), ``collate``
and ``make_loader``. See ``collate`` for the batch keys, shapes and units."""

from __future__ import annotations

from typing import Callable

import torch

from cam4docc.data.config import DataConfig, DataError
from cam4docc.data.dataset import InputSpec, OccupancyDataset, collate, select_subset


def make_loader(dataset: OccupancyDataset, config: DataConfig, shuffle: bool,
                sampler: torch.utils.data.Sampler | None = None,
                worker_init_fn: Callable[[int], None] | None = None) -> torch.utils.data.DataLoader:
    """A DataLoader with the configured batch size and workers (Lightning adds the
    distributed sampler itself under DDP); ``sampler``: the order instead of ``shuffle``;
    ``worker_init_fn``: run in each worker process as it starts."""
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=config.batch_size,
        shuffle=shuffle if sampler is None else None,
        sampler=sampler,
        num_workers=config.workers,
        collate_fn=collate,
        pin_memory=torch.cuda.is_available(),
        persistent_workers=config.workers > 0,
        drop_last=False,
        worker_init_fn=worker_init_fn,
    )


__all__ = ["DataConfig", "DataError", "InputSpec", "OccupancyDataset", "collate", "make_loader", "select_subset"]
