"""Model inputs from built sequences: ``OccupancyDataset`` (one sequence per item), ``collate``
and ``make_loader``. See ``collate`` for the batch keys, shapes and units."""

from __future__ import annotations

import torch

from cam4docc.data.config import DataConfig, DataError
from cam4docc.data.dataset import InputSpec, OccupancyDataset, collate, select_subset


def make_loader(dataset: OccupancyDataset, config: DataConfig, shuffle: bool,
                sampler: torch.utils.data.Sampler | None = None) -> torch.utils.data.DataLoader:
    """A DataLoader with the configured batch size and workers (Lightning adds the
    distributed sampler itself under DDP); ``sampler``: the order instead of ``shuffle``."""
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
    )


__all__ = ["DataConfig", "DataError", "InputSpec", "OccupancyDataset", "collate", "make_loader", "select_subset"]
