"""Reading ``.npz`` files fast: the members inflated by ISA-L (``isal``), ~3x zlib's speed.

The files are the ones ``np.savez_compressed`` and ``io.atomic.write_npz_deterministic``
write (zip, deflate): nothing on disk changes, only the reader. Why ``isal`` (a dependency):
inflating a task-4 sequence's key frames and forecast (~10 MB of arrays on the eval benchmark's
voxels) costs ~33 ms of CPU with zlib and ~11 ms with ISA-L (``benchmarks/bench_eval.py``);
each member's CRC-32 is still checked. The arrays are writable, as ``np.load``'s (one copy of the
inflated bytes: ~1 ms for 10 MB).
"""

from __future__ import annotations

import ast
import os
import re
import struct
import zipfile
import zlib
from typing import Callable

import numpy as np
from isal import isal_zlib

_LOCAL_HEADER = struct.Struct("<4s22xHH")  # signature, ..., file name length, extra field length
#: A ``.npy`` header as numpy writes it for a plain (not structured) dtype.
_SIMPLE_HEADER = re.compile(r"\{'descr': '([<>|=][a-zA-Z]\d*)', 'fortran_order': (True|False), "
                            r"'shape': \(((?:\d+, ?)*\d*)\), \} *\n")


def read_npz(path: str | os.PathLike, keep: Callable[[str], bool] | None = None,
             writable: bool = True) -> dict[str, np.ndarray]:
    """The arrays of ``path`` (name without ``.npy`` -> array) whose names ``keep`` accepts
    (all when None), writable unless ``writable`` is False (then read-only views of the inflated
    bytes, one copy less). Raises what ``cam4docc.errors.damaged_file_errors`` lists on a
    damaged file (zipfile.BadZipFile for a bad CRC, zlib.error for bad deflate data)."""
    arrays = {}
    with open(path, "rb") as handle, zipfile.ZipFile(handle) as archive:
        for info in archive.infolist():
            name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            if keep is not None and not keep(name):
                continue
            handle.seek(info.header_offset)
            signature, name_length, extra_length = _LOCAL_HEADER.unpack(handle.read(_LOCAL_HEADER.size))
            if signature != b"PK\x03\x04":
                raise zipfile.BadZipFile(f"{info.filename}: bad local header")
            handle.seek(info.header_offset + _LOCAL_HEADER.size + name_length + extra_length)
            data = handle.read(info.compress_size)
            if info.compress_type == zipfile.ZIP_DEFLATED:
                try:
                    data = isal_zlib.decompress(data, -15, max(info.file_size, 1))
                except isal_zlib.error as error:
                    raise zlib.error(f"{info.filename}: {error}") from error
            elif info.compress_type != zipfile.ZIP_STORED:
                with archive.open(info) as member:  # (another codec: zipfile's own reader)
                    data = member.read()
            if len(data) != info.file_size or isal_zlib.crc32(data) != info.CRC:
                raise zipfile.BadZipFile(f"{info.filename}: bad CRC-32 or size")
            arrays[name] = _npy_array(bytearray(data) if writable else data)
    return arrays


def _npy_array(data: bytes | bytearray) -> np.ndarray:
    """The array of one ``.npy`` file's bytes (no pickled objects), a view of them."""
    buffer = memoryview(data)
    version = tuple(buffer[6:8])
    if bytes(buffer[:6]) != b"\x93NUMPY" or version not in ((1, 0), (2, 0), (3, 0)):
        raise ValueError("not a .npy member")
    length_size = 2 if version == (1, 0) else 4
    header_length = int.from_bytes(buffer[8:8 + length_size], "little")
    start = 8 + length_size
    text = bytes(buffer[start:start + header_length]).decode("latin1")
    simple = _SIMPLE_HEADER.fullmatch(text)  # (what numpy writes for a plain array: parsed without ast)
    if simple:
        dtype, fortran_order = np.dtype(simple[1]), simple[2] == "True"
        shape = tuple(int(size) for size in simple[3].replace(",", " ").split())
    else:
        header = ast.literal_eval(text)
        if not isinstance(header, dict) or not {"descr", "fortran_order", "shape"} <= set(header):
            raise ValueError(f"malformed .npy header {header!r}")
        dtype, fortran_order = np.lib.format.descr_to_dtype(header["descr"]), header["fortran_order"]
        shape = tuple(int(size) for size in header["shape"])
    if dtype.hasobject:
        raise ValueError("object arrays are not read (no pickles)")
    count = int(np.prod(shape, dtype=np.int64))
    array = np.frombuffer(data, dtype, count=count, offset=start + header_length)
    return array.reshape(shape[::-1]).T if fortran_order else array.reshape(shape)
