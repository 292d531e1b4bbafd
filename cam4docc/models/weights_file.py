"""Reading weight files safely: one place for ``torch.load`` of checkpoints and state dicts."""

from __future__ import annotations

import os
import pickle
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
    except pickle.UnpicklingError as failure:
        if not str(failure).startswith("Weights only load failed"):  # (a damaged pickle, not a refused one)
            raise error(f"{what} {path}: cannot read it: {failure}") from failure
        # refused by weights_only: never run, and torch's advice to load it with weights_only=False is not passed on
        raise error(f"{what} {path}: refused: it holds Python objects, not only tensors and plain containers "
                    f"({_refusal_reason(failure)}); cam4docc loads weights only, never code") from failure
    except Exception as failure:  # torch raises many kinds (zip, pickle, ...): name the file
        raise error(f"{what} {path}: cannot read it: {failure}") from failure


def _refusal_reason(failure: Exception) -> str:
    """The line of torch's weights-only refusal that says what the file holds (e.g. "Trying to
    load unsupported GLOBAL posix.system ..."), without its advice to load with
    ``weights_only=False``, which would run that code."""
    for line in str(failure).splitlines():
        line = line.strip().removeprefix("WeightsUnpickler error:").strip()
        if line and "weights_only" not in line.lower() and "weights only" not in line.lower() \
                and not line.startswith(("Check the documentation", "(1)", "(2)")):
            return line.split(" Please ")[0].rstrip(".")
    return "an object torch's weights-only loader refuses"
