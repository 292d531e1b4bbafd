"""Reading weight files safely: one place for ``torch.load`` of checkpoints and state dicts."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from cam4docc.config import ConfigError


def load_weights_file(path: str | os.PathLike, what: str, error: type[Exception] = ConfigError) -> Any:
    """``torch.load(path, weights_only=True)`` onto the CPU: nothing in the file can run code, and
    nothing is ever downloaded. A missing or unreadable file raises ``error`` naming ``what`` (the
    option or role of the file) and the path."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} {path}: no such file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as failure:  # torch raises many kinds (zip, pickle, ...): name the file
        raise error(f"{what} {path}: cannot read it: {failure}") from failure
