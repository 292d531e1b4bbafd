"""Reading ``.npz`` files fast: the members inflated by ISA-L (``isal``), ~3x zlib's speed.

The files are the ones ``np.savez_compressed`` and ``io.atomic.write_npz_deterministic``
write (zip, deflate): nothing on disk changes, only the reader. Why ``isal`` (a dependency):
inflating a task-4 sequence's key frames and forecast (~10 MB of arrays on the eval benchmark's
voxels) costs ~33 ms of CPU with zlib and ~11 ms with ISA-L (``benchmarks/bench_eval.py``);
each member's CRC-32 is still checked. The arrays are writable, as ``np.load``'s (one copy of the
inflated bytes: ~1 ms for 10 MB).

Hostile files (docs/failure-modes.md, F*): a member never inflates past the size its zip header
declares, that size is checked against the caller's bound (``limit``: what the grid and the
members read before allow) before anything is inflated, and the ``.npy`` header's shape x dtype
must fill the member exactly before any array is made of it. So a small file that declares, or
inflates to, gigabytes is refused with the memory of its compressed bytes.
"""

from __future__ import annotations

import ast
import os
import re
import struct
import zipfile
import zlib
from typing import Callable, Iterable

import numpy as np
from isal import isal_zlib

_LOCAL_HEADER = struct.Struct("<4s22xHH")  # signature, ..., file name length, extra field length
#: A ``.npy`` header as numpy writes it for a plain (not structured) dtype.
#: The most bytes a member's ``.npy`` header may take (numpy writes 128 for the plain arrays stored here).
MAX_HEADER_BYTES = 4096
#: ``limit(name, arrays read so far)`` -> (the most bytes of member ``name``'s array data, what they
#: are, e.g. "1200 uint8 labels"), or None for no bound beyond the zip header's declared size.
Limit = Callable[[str, dict], "tuple[int, str] | None"]
_SIMPLE_HEADER = re.compile(r"\{'descr': '([<>|=][a-zA-Z]\d*)', 'fortran_order': (True|False), "
                            r"'shape': \(((?:\d+, ?)*\d*)\), \} *\n")


def read_npz(path: str | os.PathLike, keep: Callable[[str], bool] | None = None,
             writable: bool = True, limit: Limit | None = None, first: Iterable[str] = ()) -> dict[str, np.ndarray]:
    """The arrays of ``path`` (name without ``.npy`` -> array) whose names ``keep`` accepts
    (all when None), writable unless ``writable`` is False (then read-only views of the inflated
    bytes, one copy less). ``limit`` bounds each member before it is inflated (``Limit``; a
    member declaring more is refused, ValueError naming it and what it declares); the members
    named in ``first`` are read before the others, so that ``limit`` can use them (a frame count
    bounds the voxels). Raises what ``cam4docc.errors.damaged_file_errors`` lists on a damaged
    file (zipfile.BadZipFile for a bad CRC or a member inflating past its size, zlib.error for bad
    deflate data, ValueError for a member that is too large or not a plain ``.npy`` array)."""
    arrays = {}
    first = tuple(first)
    with open(path, "rb") as handle, zipfile.ZipFile(handle) as archive:
        members = [(_member_name(info), info) for info in archive.infolist()]
        members = [member for member in members if keep is None or keep(member[0])]
        members.sort(key=lambda member: member[0] not in first)  # (stable: the others keep the file's order)
        for name, info in members:
            bound = limit(name, arrays) if limit is not None else None
            if bound is not None and info.file_size > bound[0] + MAX_HEADER_BYTES:
                raise ValueError(f"{info.filename}: {_declared(handle, info)}, more than {bound[1]} take "
                                 f"({bound[0]} bytes)")
            data = _member_bytes(handle, info)
            if info.compress_type == zipfile.ZIP_DEFLATED:
                try:  # (one byte past the declared size at most: a lying header cannot make it inflate gigabytes)
                    data = isal_zlib.decompressobj(-15).decompress(data, info.file_size + 1)
                except isal_zlib.error as error:
                    raise zlib.error(f"{info.filename}: {error}") from error
                if len(data) > info.file_size:
                    raise zipfile.BadZipFile(f"{info.filename}: inflates past its declared {info.file_size} bytes")
            elif info.compress_type != zipfile.ZIP_STORED:
                with archive.open(info) as member:  # (another codec: zipfile's own reader, as bounded)
                    data = member.read(info.file_size + 1)
            if len(data) != info.file_size or isal_zlib.crc32(data) != info.CRC:
                raise zipfile.BadZipFile(f"{info.filename}: bad CRC-32 or size")
            try:
                arrays[name] = _npy_array(bytearray(data) if writable else data)
            except ValueError as error:
                raise ValueError(f"{info.filename}: {error}") from None
    return arrays


def _member_name(info: zipfile.ZipInfo) -> str:
    return info.filename[:-4] if info.filename.endswith(".npy") else info.filename


def _member_bytes(handle, info: zipfile.ZipInfo, size: int | None = None) -> bytes:
    """The first ``size`` (default: all) stored bytes of one member, after its local header."""
    handle.seek(info.header_offset)
    signature, name_length, extra_length = _LOCAL_HEADER.unpack(handle.read(_LOCAL_HEADER.size))
    if signature != b"PK\x03\x04":
        raise zipfile.BadZipFile(f"{info.filename}: bad local header")
    handle.seek(info.header_offset + _LOCAL_HEADER.size + name_length + extra_length)
    return handle.read(info.compress_size if size is None else min(size, info.compress_size))


def _declared(handle, info: zipfile.ZipInfo) -> str:
    """What a member too large to read declares: its ``.npy`` header's dtype and shape when the
    first bytes hold one (inflated alone: only this error pays for it), and its size."""
    text = f"{info.file_size} bytes declared"
    try:
        head = _member_bytes(handle, info, MAX_HEADER_BYTES + 16)
        if info.compress_type == zipfile.ZIP_DEFLATED:
            head = zlib.decompressobj(-15).decompress(head, MAX_HEADER_BYTES + 16)
        dtype, _, shape, _ = _npy_header(memoryview(head))
    except (ValueError, SyntaxError, zlib.error, zipfile.BadZipFile):
        return text
    return f"{dtype} {shape} ({text})"


def _npy_header(buffer: memoryview) -> tuple[np.dtype, bool, tuple[int, ...], int]:
    """(dtype, fortran order, shape, where the data start) of a ``.npy`` file's first bytes."""
    version = tuple(buffer[6:8])
    if bytes(buffer[:6]) != b"\x93NUMPY" or version not in ((1, 0), (2, 0), (3, 0)):
        raise ValueError("not a .npy member")
    length_size = 2 if version == (1, 0) else 4
    header_length = int.from_bytes(buffer[8:8 + length_size], "little")
    start = 8 + length_size
    if header_length > MAX_HEADER_BYTES or start + header_length > len(buffer):
        raise ValueError(f"a .npy header of {header_length} bytes")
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
    if any(size < 0 for size in shape):
        raise ValueError(f"a .npy header of shape {shape}")
    return dtype, fortran_order, shape, start + header_length


def _npy_array(data: bytes | bytearray) -> np.ndarray:
    """The array of one ``.npy`` file's bytes (no pickled objects), a view of them; ValueError
    unless its header's shape x dtype fills them exactly."""
    dtype, fortran_order, shape, start = _npy_header(memoryview(data))
    count = int(np.prod(shape, dtype=object))  # (exact: a hostile shape's product does not wrap around)
    if count * dtype.itemsize != len(data) - start:
        raise ValueError(f"its .npy header declares {dtype} {shape} ({count * dtype.itemsize} bytes), "
                         f"the member holds {len(data) - start}")
    array = np.frombuffer(data, dtype, count=count, offset=start)
    return array.reshape(shape[::-1]).T if fortran_order else array.reshape(shape)
