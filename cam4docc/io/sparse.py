"""Sparse voxel frames: the in-memory and on-disk form of labels and predictions.

A ``SparseFrames`` holds T frames of a voxel grid; frame t's non-empty voxels are
``index[offsets[t]:offsets[t+1]]`` (flat indices, strictly increasing inside a frame) with
per-voxel payloads (class ids, instance ids, ...) in ``values``.

On disk, indices are delta-encoded per frame (the first index apart, then the gaps between
neighbours as LEB128 varints, ``gaps``: one byte for a gap under 128) before deflate:
neighbouring voxels of one object differ by 1, so the stream compresses ~50x. Files written
before the varints hold ``delta`` (the gaps in the smallest unsigned type) and are read as well.
Why varints: a byte per voxel where scattered voxels need two in uint16, which then halves what
is inflated, or need not be inflated at all (``io.atomic.write_npz_deterministic`` stores a
member that deflate barely shrinks).
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: The members that hold a frame's flat indices (``gaps``; ``delta`` in files before it).
_INDEX_MEMBERS = ("offsets", "first", "gaps", "delta")
#: The most frames a stored SparseFrames holds (its offsets are read first, and bound the rest).
MAX_FRAMES = 4096
#: Bytes per voxel of each stored member, the largest type a reader takes (``MemberLimit``):
#: class ids uint8, instance ids int32 (uint16 when they fit), flow 3 x float32, varint gaps at
#: most 5 bytes (values below 2**35), ``delta`` gaps of older files any unsigned type.
_BYTES_PER_VOXEL = {"label": (1, "uint8 labels"), "cls": (1, "uint8 classes"), "instance": (4, "int32 instance ids"),
                    "flow": (12, "float32 x 3 flow vectors"), "gaps": (5, "varint gaps"), "delta": (8, "gaps")}


@dataclasses.dataclass
class _Frames:
    """T frames of voxels over a grid of ``shape`` (X, Y, Z): frame t's are
    ``index[offsets[t]:offsets[t+1]]`` (flat indices), with per-voxel payloads in ``values``."""

    shape: tuple[int, int, int]
    offsets: np.ndarray
    index: np.ndarray
    values: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return len(self.offsets) - 1


@dataclasses.dataclass
class SparseFrames(_Frames):
    """T sparse frames over a grid of ``shape`` (X, Y, Z).

    offsets: int64 (T + 1,); index: int64 (M,) flat voxel indices, sorted inside each frame;
    values: name -> array (M, ...) of per-voxel payloads.
    """

    def frame(self, t: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Flat indices of frame t and their payloads."""
        lo, hi = self.offsets[t], self.offsets[t + 1]
        return self.index[lo:hi], {name: value[lo:hi] for name, value in self.values.items()}

    def select(self, keep: np.ndarray, names: tuple[str, ...] | None = None) -> "SparseFrames":
        """The voxels where ``keep`` (bool M), with the payloads ``names`` (None: all)."""
        kept = np.cumsum(np.concatenate([[0], keep]), dtype=np.int64)[self.offsets]  # kept voxels before each offset
        names = tuple(self.values) if names is None else names
        return SparseFrames(self.shape, kept, self.index[keep], {name: self.values[name][keep] for name in names})

    def to_dense(self, name: str, dtype=None, fill=0) -> np.ndarray:
        """Dense ``T x X x Y x Z`` array of payload ``name`` (``fill`` elsewhere)."""
        value = self.values[name]
        dense = np.full((self.num_frames, int(np.prod(self.shape))), fill, dtype=dtype or value.dtype)
        frame_of = np.repeat(np.arange(self.num_frames), np.diff(self.offsets))
        dense[frame_of, self.index] = value
        return dense.reshape((self.num_frames,) + tuple(self.shape))

    @classmethod
    def from_frames(
        cls, shape: tuple[int, int, int], frames: list[tuple[np.ndarray, dict[str, np.ndarray]]]
    ) -> "SparseFrames":
        """From per-frame (flat index, payloads); each frame is sorted by index here."""
        indices, payloads, offsets = [], {}, [0]
        names = sorted(frames[0][1]) if frames else []
        for index, values in frames:
            index = np.asarray(index, dtype=np.int64)
            order = np.argsort(index, kind="stable")
            indices.append(index[order])
            for name in names:
                payloads.setdefault(name, []).append(np.asarray(values[name])[order])
            offsets.append(offsets[-1] + len(index))
        return cls(
            shape=tuple(int(s) for s in shape),
            offsets=np.asarray(offsets, dtype=np.int64),
            index=np.concatenate(indices) if indices else np.zeros(0, np.int64),
            values={name: np.concatenate(parts) for name, parts in payloads.items()},
        )

    @classmethod
    def concatenate(
        cls, shape: tuple[int, int, int], frames: list[tuple[np.ndarray, dict[str, np.ndarray]]]
    ) -> "SparseFrames":
        """``from_frames`` for frames whose flat indices are already sorted and unique, without
        sorting them again."""
        names = sorted(frames[0][1]) if frames else []
        offsets = np.cumsum([0] + [len(index) for index, _ in frames]).astype(np.int64)
        index = np.concatenate([f[0] for f in frames], dtype=np.int64) if frames else np.zeros(0, np.int64)
        values = {name: np.concatenate([f[1][name] for f in frames]) for name in names}
        return cls(tuple(int(v) for v in shape), offsets, index, values)

    @classmethod
    def from_dense(cls, dense: np.ndarray, name: str, background=0) -> "SparseFrames":
        """From a dense ``T x X x Y x Z`` array: voxels != ``background`` are kept."""
        frames = []
        flat = dense.reshape(dense.shape[0], -1)
        for t in range(dense.shape[0]):
            index = np.flatnonzero(flat[t] != background)
            frames.append((index, {name: flat[t, index]}))
        return cls.from_frames(dense.shape[1:], frames)

    # ----------------------------------------------------------------------- encoding
    def encode(self, prefix: str) -> dict[str, np.ndarray]:
        """Arrays to store in an npz under ``prefix``: ``first`` (each frame's first flat index,
        int64 T) and ``gaps`` (the gaps after it, 0 at each frame's start, as ``varint_encode``
        bytes: neighbouring voxels differ by 1, so mostly one byte a voxel)."""
        delta = delta_encode(self.index, self.offsets)
        starts = self.offsets[:-1][np.diff(self.offsets) > 0]
        first = np.zeros(self.num_frames, np.int64)
        first[np.diff(self.offsets) > 0] = delta[starts]
        delta[starts] = 0
        arrays = {f"{prefix}/offsets": self.offsets, f"{prefix}/first": first, f"{prefix}/gaps": varint_encode(delta)}
        for name, value in self.values.items():
            arrays[f"{prefix}/{name}"] = value
        return arrays

    @classmethod
    def decode(cls, arrays, prefix: str, shape: tuple[int, int, int], dtype=np.int64) -> "SparseFrames":
        """Inverse of ``encode``; ``arrays`` is an open npz or a dict; ``dtype``: of the flat
        indices, int64 or int32 (half the bytes, for a reader that takes them: the counts)."""
        offsets = stored_offsets(arrays, prefix, shape)
        varints = f"{prefix}/gaps" in arrays
        delta = np.asarray(arrays[f"{prefix}/gaps" if varints else f"{prefix}/delta"])
        # varints: one byte a voxel at least (all of them are checked as decoded); older gaps: one entry a voxel
        if (varints and offsets[-1] > len(delta)) or (not varints and offsets[-1] != len(delta)):
            raise ValueError(f"{prefix}: offsets list {offsets[-1]} voxels, {len(delta)} gaps are stored")
        first = None
        if f"{prefix}/first" in arrays:  # (files before the first index was stored apart have it in delta)
            first = np.asarray(arrays[f"{prefix}/first"], dtype=np.int64)
            if first.shape != (len(offsets) - 1,):
                raise ValueError(f"{prefix}/first: {first.shape} entries for {len(offsets) - 1} frames")
        try:
            index = (varint_decode if varints else delta_decode)(delta, offsets, first, dtype)
        except ValueError as error:
            raise ValueError(f"{prefix}: {error}") from None
        filled = np.diff(offsets) > 0
        # unsigned gaps: each frame is non-decreasing, so its first and last index bound it
        ends = np.concatenate([index[offsets[:-1][filled]], index[offsets[1:][filled] - 1]]) \
            if delta.dtype.kind == "u" else index
        if len(ends) and (ends.min() < 0 or ends.max() >= int(np.prod(shape))):
            raise ValueError(f"{prefix}: voxel indices outside the {tuple(shape)} grid")
        start = f"{prefix}/"
        values = {
            key[len(start):]: np.asarray(arrays[key])
            for key in arrays.keys() if key.startswith(start) and key[len(start):] not in _INDEX_MEMBERS
        }
        for name, value in values.items():
            if len(value) != len(index) or value.dtype.kind not in "biuf":
                raise ValueError(f"{prefix}/{name}: {len(value)} {value.dtype} values for {len(index)} voxels")
        return cls(tuple(int(s) for s in shape), offsets, index, values)


def stored_offsets(arrays, prefix: str, shape: tuple[int, int, int]) -> np.ndarray:
    """The stored ``{prefix}/offsets`` (int64 T + 1) of a SparseFrames over a grid of ``shape``;
    ValueError unless they are integers 0 .. M, non-decreasing, at most ``MAX_FRAMES`` frames and
    no frame listing more voxels than the grid has (checked before any voxel is read)."""
    stored = np.asarray(arrays[f"{prefix}/offsets"])
    if stored.dtype.kind not in "iu" or stored.ndim != 1 or not 1 <= len(stored) <= MAX_FRAMES + 1:
        raise ValueError(f"{prefix}/offsets: {stored.dtype} {stored.shape}, not int64 (frames + 1,) with at most "
                         f"{MAX_FRAMES} frames")
    offsets = stored.astype(np.int64)
    values = offsets.tolist()  # (a few frames: plain Python is quicker than numpy's reductions)
    voxels = int(shape[0]) * int(shape[1]) * int(shape[2])
    if values[0] != 0 or any(not 0 <= b - a <= voxels for a, b in zip(values, values[1:])):
        raise ValueError(f"{prefix}: offsets {_summary(offsets)} are not 0 .. the voxels, increasing by at most "
                         f"the {voxels} voxels of the {tuple(shape)} grid a frame")
    return offsets


def _summary(values: np.ndarray) -> str:
    return str(values.tolist()) if len(values) <= 8 else f"[{values[0]}, ..., {values[-1]}] ({len(values)})"


class MemberLimit:
    """``io.npz.Limit`` of the members of a SparseFrames stored under ``prefix`` over a grid of
    ``shape``: the most array bytes each can hold, from its offsets (read before the other members:
    ``read_npz(first=...)``, checked once per file by ``stored_offsets``): the voxels they list,
    each member's type at its largest (``_BYTES_PER_VOXEL``). None for a member of another prefix;
    ValueError for bad offsets, or a member of the prefix read before them. One per file read."""

    def __init__(self, prefix: str, shape: tuple[int, int, int]):
        self.prefix, self.shape = prefix, shape
        self.frames: int | None = None  # (and the voxels: from the offsets, once they are read)
        self.voxels = 0

    def __call__(self, name: str, arrays: dict) -> tuple[int, str] | None:
        if not name.startswith(f"{self.prefix}/"):
            return None
        member = name[len(self.prefix) + 1:]
        if member == "offsets":
            return 8 * (MAX_FRAMES + 1), f"the offsets of {MAX_FRAMES} frames"
        if self.frames is None:
            if f"{self.prefix}/offsets" not in arrays:
                raise ValueError(f"{name}: no array '{self.prefix}/offsets' to bound it (read first)")
            offsets = stored_offsets(arrays, self.prefix, self.shape)
            self.frames, self.voxels = len(offsets) - 1, int(offsets[-1])
        if member == "first":
            return 8 * self.frames, f"the first flat index of {self.frames} frames"
        size, what = _BYTES_PER_VOXEL.get(member, (8, "values"))
        return size * self.voxels, f"{self.voxels} voxels' {what}"


@dataclasses.dataclass
class UnorderedFrames(_Frames):
    """T frames of a grid of ``shape`` whose voxels are listed in no particular order: frame t's
    are ``index[offsets[t]:offsets[t+1]]`` (flat indices, int32 or int64, each listed once),
    with payloads in ``values``. What scoring needs of a fine task's labels
    (``io.labels.read_fine_task_labels``), the sort of ``SparseFrames`` skipped."""

    @classmethod
    def concatenate(cls, shape: tuple[int, int, int],
                    frames: list[tuple[np.ndarray, dict[str, np.ndarray]]]) -> "UnorderedFrames":
        """From per-frame (flat index, payloads) (int32 indices when every frame's fit)."""
        names = sorted(frames[0][1]) if frames else []
        offsets = np.cumsum([0] + [len(index) for index, _ in frames]).astype(np.int64)
        dtype = np.int32 if np.prod(shape) < 1 << 31 else np.int64
        index = np.concatenate([f[0] for f in frames], dtype=dtype) if frames else np.zeros(0, dtype)
        values = {name: np.concatenate([f[1][name] for f in frames]) for name in names}
        return cls(tuple(int(v) for v in shape), offsets, index, values)

    def sorted(self) -> SparseFrames:
        """The same voxels as ``SparseFrames`` (each frame sorted by flat index, int64)."""
        frames = []
        for lo, hi in zip(self.offsets[:-1], self.offsets[1:]):
            frames.append((self.index[lo:hi], {name: value[lo:hi] for name, value in self.values.items()}))
        return SparseFrames.from_frames(self.shape, frames)


def delta_encode(index: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Flat indices sorted per frame -> uint32 deltas (each frame restarts from 0)."""
    index = np.asarray(index, dtype=np.int64)
    delta = np.diff(index, prepend=0)
    starts = offsets[:-1][np.diff(offsets) > 0]
    delta[starts] = index[starts]
    if len(delta) and (delta.min() < 0 or delta.max() >= 2**32):
        raise ValueError("delta_encode: indices must be sorted inside each frame and < 2**32")
    return delta.astype(np.uint32)


def varint_encode(values: np.ndarray) -> np.ndarray:
    """Non-negative integers (< 2**35) as LEB128 varints, uint8: each value in groups of 7 bits,
    the lowest first, the high bit set on every byte but its last (values under 128: one byte)."""
    values = np.asarray(values).astype(np.uint64)
    if len(values) and values.max() >= 1 << 35:
        raise ValueError("varint_encode: values must be below 2**35")
    lengths = np.ones(len(values), np.int64)
    for group in range(1, 5):
        lengths += values >= np.uint64(1 << (7 * group))
    starts = np.cumsum(lengths) - lengths
    data = np.empty(int(lengths.sum()), np.uint8)
    for group in range(int(lengths.max()) if len(values) else 0):
        longer = lengths > group
        more = (lengths[longer] > group + 1).astype(np.uint8) << 7
        group_bits = (values[longer] >> np.uint64(7 * group)) & np.uint64(127)
        data[starts[longer] + group] = group_bits.astype(np.uint8) | more
    return data


def varint_decode(data: np.ndarray, offsets: np.ndarray, first: np.ndarray | None = None,
                  dtype=np.int64) -> np.ndarray:
    """``delta_decode`` of ``varint_encode``'s bytes (uint8): ``offsets[-1]`` values, all of
    ``data`` and nothing beyond it (ValueError otherwise)."""
    from cam4docc.io import kernels  # (numba, imported when first needed)

    offsets = np.array(offsets, np.int64)
    first = np.zeros(len(offsets) - 1, np.int64) if first is None else np.array(first, np.int64)
    index = np.empty(offsets[-1], dtype)
    if np.asarray(data).dtype != np.uint8:
        raise ValueError(f"varint gaps must be uint8, not {np.asarray(data).dtype}")
    largest, used = kernels.varint_decode(np.asarray(data), offsets, first, index)
    if used != len(data):
        raise ValueError(f"{len(data)} bytes of varint gaps do not hold the {offsets[-1]} voxels listed")
    if largest > np.iinfo(dtype).max:
        raise ValueError(f"varint_decode: flat index {largest} does not fit {np.dtype(dtype).name}")
    return index


def delta_decode(delta: np.ndarray, offsets: np.ndarray, first: np.ndarray | None = None,
                 dtype=np.int64) -> np.ndarray:
    """Inverse of ``delta_encode``: flat indices (int64, or ``dtype`` int32: ValueError when one
    is 2**31 or more), one running sum per frame (plus the frame's ``first`` index, int64 T,
    when given)."""
    from cam4docc.io import kernels  # (numba, imported when first needed; numpy's cumsum is ~3x slower)

    offsets = np.array(offsets, np.int64)  # (copies of the small arrays: writable, one compiled variant)
    index = np.empty(len(delta), dtype)
    first = np.zeros(len(offsets) - 1, np.int64) if first is None else np.array(first, np.int64)
    delta = np.asarray(delta)
    largest = kernels.delta_decode(delta.astype(np.int64) if delta.dtype == np.uint64 else delta, offsets, first,
                                   index)
    if largest > np.iinfo(dtype).max:
        raise ValueError(f"delta_decode: flat index {largest} does not fit {np.dtype(dtype).name}")
    return index
