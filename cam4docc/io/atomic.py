"""Atomic file writes: write to a temporary name in the same folder, then rename.

A reader (or a build killed half-way) never sees a partial file."""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from isal import isal_zlib


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as error:  # read-only, full, no permission: name the file asked for, not its temporary name
        error.filename = str(path)
        raise
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the usual mode
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as error:
        if error.filename in (None, str(tmp_path)):  # a failed write() names no file: name the one being written
            error.filename = str(path)
        raise
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | os.PathLike, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=1, sort_keys=False) + "\n")


#: A member is deflated only when that saves at least this share of its bytes. Inflating costs
#: ~3 ns of CPU a byte (ISA-L), every time a file is read; a member that deflate shrinks by a
#: fifth (the gaps of scattered voxels) is cheaper to read stored, for a few bytes more on disk.
DEFLATE_MIN_SAVING = 0.25


def write_npz_deterministic(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> None:
    """Like ``np.savez_compressed`` (``np.load`` reads it), but byte-identical for identical
    arrays (every member gets a fixed timestamp, where numpy stamps the current time, so a
    rebuilt file equals the old one) and each member deflated only where that pays
    (``DEFLATE_MIN_SAVING``, judged by ISA-L's fast level 1), else stored."""
    with zipfile.ZipFile(path, "w") as archive:
        for name, value in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asanyarray(value), allow_pickle=False)
            data = buffer.getbuffer()
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            deflated = len(isal_zlib.compress(data, 1)) <= (1 - DEFLATE_MIN_SAVING) * len(data)
            info.compress_type = zipfile.ZIP_DEFLATED if deflated else zipfile.ZIP_STORED
            archive.writestr(info, data)
