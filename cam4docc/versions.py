"""The torch / torchvision pair: torchvision is built against one torch release, and a mismatched
pair fails deep inside ``import torchvision`` (``operator torchvision::nms does not exist``).
``check_torch_pair`` names the mismatch in one line instead, from the installed metadata (without
importing torch)."""

from __future__ import annotations

import re
from importlib import metadata

#: torch 2.N ships with torchvision 0.(N + 15): 2.0 / 0.15, ..., 2.14 / 0.29.
TORCHVISION_MINOR_OFFSET = 15


def _major_minor(text: str) -> tuple[int, int] | None:
    match = re.match(r"(\d+)\.(\d+)", text)
    return (int(match[1]), int(match[2])) if match else None


def torch_pair_problem(torch_version: str, torchvision_version: str) -> str | None:
    """One line saying why the two versions do not pair, or None when they do (or are unknown)."""
    torch_, vision = _major_minor(torch_version), _major_minor(torchvision_version)
    if torch_ is None or vision is None or torch_[0] != 2:
        return None
    wanted = (0, torch_[1] + TORCHVISION_MINOR_OFFSET)
    if vision == wanted:
        return None
    return (f"cam4docc: torchvision {torchvision_version} does not match torch {torch_version} (it needs torchvision "
            f"0.{wanted[1]}.x); install the pair, e.g. pip install 'torchvision==0.{wanted[1]}.*'")


def check_torch_pair() -> None:
    """ImportError with one line when the installed torch and torchvision do not pair."""
    try:
        problem = torch_pair_problem(metadata.version("torch"), metadata.version("torchvision"))
    except metadata.PackageNotFoundError as error:
        raise ImportError(f"cam4docc: {error.name} is not installed (pip install cam4docc installs it)") from error
    if problem:
        raise ImportError(problem)
