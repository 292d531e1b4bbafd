"""Compiled (numba) loops behind reading fine labels: ``cam4docc eval`` of a fine task spends
its time here, a few passes over each frame's voxels instead of numpy's dozens.

Why numba (a dependency): moving the Nf future key frames of ~300k voxels each into the
present frame costs ~80 ms of CPU per sequence as numpy passes over arrays (candidates, float32
tests, a sort of the keys) and a fraction of it compiled (``benchmarks/bench_eval.py``,
docs/protocol.md). The kernels are compiled once per machine (``cache=True``: later processes
load them from ``__pycache__``) and this module is imported only when a kernel is first needed
(importing numba costs ~0.3 s).

The float32 arithmetic of ``moved_voxels`` is, operation by operation, that of the numpy
formulation it replaced: products and sums rounded to float32 in the same order, so the
resampled voxels are identical. No kernel reassigns an array variable inside a loop (numba then
reference-counts it at every step: several times slower).
"""

from __future__ import annotations

import threading

import numpy as np
from numba import njit

_WORKSPACE = threading.local()


def workspace(name: str, size: int, dtype) -> np.ndarray:
    """This thread's scratch array ``name`` of at least ``size`` elements (its first ``size``
    returned), kept between calls: fresh arrays of megabytes cost a page fault per 4 KiB at first
    touch, as much CPU as a kernel's pass over them."""
    arrays = _WORKSPACE.__dict__
    array = arrays.get(name)
    if array is None or len(array) < size or array.dtype != dtype:
        array = arrays[name] = np.empty(max(size, 1024), dtype)
    return array[:size]

#: Bits of the present flat index sorted per radix pass (4096 counters: they stay in cache).
_DIGIT = 12


@njit(cache=True, nogil=True, inline="always")
def _reciprocal(divisor) -> np.int64:
    """2**32 / ``divisor`` rounded up: ``_source_index``'s quotients by multiply and shift."""
    return np.int64((1 << 32) // divisor + 1)


@njit(cache=True, nogil=True, inline="always")
def _source_index(value, plane, source_z, inverse_plane, inverse_z) -> tuple:
    """Source voxel (x, y, z) of flat index ``value`` (int32, below 2**30) as float32 (exact
    integers: the float32 arithmetic of the callers is that of the numpy passes). The quotients
    by multiply and shift are off by at most one, corrected (1.5x faster than float64 estimates)."""
    one = np.int32(1)
    sx = np.int32((np.int64(value) * inverse_plane) >> 32)
    rest = value - sx * plane
    sx = sx - (rest < 0) * one + (rest >= plane) * one
    rest = value - sx * plane
    sy = np.int32((np.int64(rest) * inverse_z) >> 32)
    sz = rest - sy * source_z
    sy = sy - (sz < 0) * one + (sz >= source_z) * one
    sz = rest - sy * source_z
    return np.float32(sx), np.float32(sy), np.float32(sz)


@njit(cache=True, nogil=True)
def _first_candidates(flat, source_shape, grid_shape, forward, threshold, inverse, present, flags):
    """Per source voxel i (``flat`` int32; grids below 2**30 voxels): ``present[i]`` (int32) =
    its first present candidate (the lowest index along each axis); ``flags[i]`` bits 0-2: a
    second candidate along axis k, bit 3: the first candidate lies in the grid and maps back into
    voxel i. Branch-free and in 32 bits but the quotient estimates (64-bit products): ~1.8x the
    speed of the same loop in int64 (vectors hold twice the voxels)."""
    one = np.int32(1)
    source_y, source_z = np.int32(source_shape[1]), np.int32(source_shape[2])
    grid_x, grid_y, grid_z = np.int32(grid_shape[0]), np.int32(grid_shape[1]), np.int32(grid_shape[2])
    plane = source_y * source_z
    inverse_plane, inverse_z = _reciprocal(plane), _reciprocal(source_z)
    f00, f01, f02, f03 = forward[0, 0], forward[0, 1], forward[0, 2], forward[0, 3]
    f10, f11, f12, f13 = forward[1, 0], forward[1, 1], forward[1, 2], forward[1, 3]
    f20, f21, f22, f23 = forward[2, 0], forward[2, 1], forward[2, 2], forward[2, 3]
    i00, i01, i02, i03 = inverse[0, 0], inverse[0, 1], inverse[0, 2], inverse[0, 3]
    i10, i11, i12, i13 = inverse[1, 0], inverse[1, 1], inverse[1, 2], inverse[1, 3]
    i20, i21, i22, i23 = inverse[2, 0], inverse[2, 1], inverse[2, 2], inverse[2, 3]
    threshold_x, threshold_y, threshold_z = threshold[0], threshold[1], threshold[2]
    for i in range(len(flat)):
        value = flat[i]
        fx, fy, fz = _source_index(value, plane, source_z, inverse_plane, inverse_z)
        low_x = fx * f00 + fy * f01 + fz * f02 + f03  # float32, left to right: as the numpy passes did
        low_y = fx * f10 + fy * f11 + fz * f12 + f13
        low_z = fx * f20 + fy * f21 + fz * f22 + f23
        cx, cy, cz = np.float32(np.ceil(low_x)), np.float32(np.ceil(low_y)), np.float32(np.ceil(low_z))
        extra = (low_x >= cx + threshold_x) * one + (low_y >= cy + threshold_y) * np.int32(2) \
            + (low_z >= cz + threshold_z) * np.int32(4)
        px, py, pz = np.int32(cx), np.int32(cy), np.int32(cz)
        inside = (px >= 0) & (px < grid_x) & (py >= 0) & (py < grid_y) & (pz >= 0) & (pz < grid_z)
        back = (np.floor(cx * i00 + cy * i01 + cz * i02 + i03) == fx) \
            & (np.floor(cx * i10 + cy * i11 + cz * i12 + i13) == fy) \
            & (np.floor(cx * i20 + cy * i21 + cz * i22 + i23) == fz)
        present[i] = (px * grid_y + py) * grid_z + pz
        flags[i] = np.uint8(extra + np.int32(8) * (inside & back))


@njit(cache=True, nogil=True)
def _other_candidates(extra_flat, extra_bits, num_extra, source_shape, grid_shape, forward, inverse, base, masks):
    """For the j-th voxel that has a second candidate along some axis (``extra_flat[j]`` int32
    its flat index, ``extra_bits[j]`` those axes as ``_first_candidates``' flags bits 0-2):
    ``base[j]`` (int32) = the flat index its first candidate would have, ``masks[j]`` bit o
    (1..7) = the candidate offset by (o & 1, o >> 1 & 1, o >> 2 & 1) lies along those axes, in
    the grid, and maps back into the voxel. Branch-free and in 32 bits, as ``_first_candidates``
    (all 7 tested for every voxel, vectorised: cheaper than branching on unpredictable tests)."""
    source_y, source_z = np.int32(source_shape[1]), np.int32(source_shape[2])
    grid_x, grid_y, grid_z = np.int32(grid_shape[0]), np.int32(grid_shape[1]), np.int32(grid_shape[2])
    plane = source_y * source_z
    inverse_plane, inverse_z = _reciprocal(plane), _reciprocal(source_z)
    f00, f01, f02, f03 = forward[0, 0], forward[0, 1], forward[0, 2], forward[0, 3]
    f10, f11, f12, f13 = forward[1, 0], forward[1, 1], forward[1, 2], forward[1, 3]
    f20, f21, f22, f23 = forward[2, 0], forward[2, 1], forward[2, 2], forward[2, 3]
    i00, i01, i02, i03 = inverse[0, 0], inverse[0, 1], inverse[0, 2], inverse[0, 3]
    i10, i11, i12, i13 = inverse[1, 0], inverse[1, 1], inverse[1, 2], inverse[1, 3]
    i20, i21, i22, i23 = inverse[2, 0], inverse[2, 1], inverse[2, 2], inverse[2, 3]
    for j in range(num_extra):
        value = extra_flat[j]
        fx, fy, fz = _source_index(value, plane, source_z, inverse_plane, inverse_z)
        base_x = np.int32(np.float32(np.ceil(fx * f00 + fy * f01 + fz * f02 + f03)))
        base_y = np.int32(np.float32(np.ceil(fx * f10 + fy * f11 + fz * f12 + f13)))
        base_z = np.int32(np.float32(np.ceil(fx * f20 + fy * f21 + fz * f22 + f23)))
        extra = np.int32(extra_bits[j])
        mask = np.int32(0)
        for offset in range(1, 8):  # (a constant trip count: unrolled)
            px = base_x + np.int32(offset & 1)
            py = base_y + np.int32(offset >> 1 & 1)
            pz = base_z + np.int32(offset >> 2 & 1)
            inside = (px >= 0) & (px < grid_x) & (py >= 0) & (py < grid_y) & (pz >= 0) & (pz < grid_z)
            gx, gy, gz = np.float32(px), np.float32(py), np.float32(pz)
            back = (np.floor(gx * i00 + gy * i01 + gz * i02 + i03) == fx) \
                & (np.floor(gx * i10 + gy * i11 + gz * i12 + i13) == fy) \
                & (np.floor(gx * i20 + gy * i21 + gz * i22 + i23) == fz)
            wanted = (extra & np.int32(offset)) == np.int32(offset)
            mask |= (wanted & inside & back) * np.int32(1 << offset)
        base[j] = (base_x * grid_y + base_y) * grid_z + base_z
        masks[j] = np.uint8(mask)


@njit(cache=True, nogil=True)
def _first_accepted(flat, present, flags, payload, drop, out_present, out_payload, extra_voxels, extra_flat,
                    extra_bits) -> tuple:
    """The accepted first candidates (``_first_candidates``' ``present``, ``flags``) into
    ``out_present`` (int32 present flat index) and ``out_payload`` (their source voxel's
    ``payload``: its position, or its label), and the voxels that have other candidates into
    ``extra_voxels`` (their position), ``extra_flat``, ``extra_bits`` (N scratch each); source
    voxels whose payload is ``drop`` are left out. Branch-free. Returns (written, listed)."""
    count, num_extra = 0, 0
    for i in range(len(flat)):
        kept = payload[i] != drop
        out_present[count] = present[i]
        out_payload[count] = payload[i]
        count += (flags[i] >> 3) & kept
        extra_voxels[num_extra] = i
        extra_flat[num_extra] = flat[i]
        extra_bits[num_extra] = flags[i] & 7
        num_extra += ((flags[i] & 7) != 0) & kept
    return count, num_extra


@njit(cache=True, nogil=True)
def _other_accepted(count, num_extra, extra_voxels, base, masks, payload, grid_shape, out_present,
                    out_payload) -> int:
    """After ``_first_accepted`` (``count`` written) and ``_other_candidates``: the accepted
    other candidates appended, in order of voxel, then of offset. Returns the count written."""
    plane = np.int32(grid_shape[1] * grid_shape[2])
    grid_z = np.int32(grid_shape[2])
    for j in range(num_extra):
        mask = masks[j]
        if mask == 0:
            continue
        i = extra_voxels[j]
        for offset in range(1, 8):  # branch-free: each written, kept or not
            out_present[count] = base[j] + (offset & 1) * plane + (offset >> 1 & 1) * grid_z + (offset >> 2 & 1)
            out_payload[count] = payload[i]
            count += (mask >> offset) & 1
    return count


def moved_voxels(flat, source_shape, grid_shape, forward, threshold, inverse, payload, drop,
                 out: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The present voxels that take a source voxel (int32 M present flat indices) and that
    voxel's ``payload`` (M, e.g. its position in ``flat`` or its label), in no particular order,
    leaving out the source voxels whose payload is ``drop``: views of ``out`` (int32 and
    ``payload``'s type, room for 8 per source voxel) or, without it, of this thread's workspace
    (valid until the next call).

    ``flat`` N int32 sorted source flat indices; ``source_shape`` / ``grid_shape`` int64 3
    (grids below 2**30 voxels); ``forward`` float32 3 x 4: row k gives the lowest candidate
    along axis k (the ceiling of ``forward[k] . (s, 1)``), ``threshold`` float32 3: a second
    candidate along k when that continuous index is >= its ceiling + threshold[k]; ``inverse``
    float32 3 x 4: a present voxel's continuous source index (its floor must be the source
    voxel's); ``payload`` N (int32 or uint8)."""
    present, flags = workspace("present", len(flat), np.int32), workspace("flags", len(flat), np.uint8)
    _first_candidates(flat, source_shape, grid_shape, forward, threshold, inverse, present, flags)
    if out is None:  # (only the pages written are ever mapped)
        out = workspace("moved_present", 8 * len(flat), np.int32), \
            workspace(f"moved_{np.dtype(payload.dtype).name}", 8 * len(flat), payload.dtype)
    out_present, out_payload = out
    if len(out_present) < 8 * len(flat) or len(out_payload) < 8 * len(flat):
        raise ValueError(f"moved_voxels: room for {min(map(len, out))} voxels, {8 * len(flat)} needed")
    extra_voxels = workspace("extra_voxels", len(flat), np.int64)
    extra_flat, extra_bits = workspace("extra_flat", len(flat), np.int32), workspace("extra_bits", len(flat), np.uint8)
    base, masks = workspace("extra_base", len(flat), np.int32), workspace("extra_masks", len(flat), np.uint8)
    count, num_extra = _first_accepted(flat, present, flags, payload, drop, out_present, out_payload, extra_voxels,
                                       extra_flat, extra_bits)
    _other_candidates(extra_flat, extra_bits, num_extra, source_shape, grid_shape, forward, inverse, base, masks)
    count = _other_accepted(count, num_extra, extra_voxels, base, masks, payload, grid_shape, out_present,
                            out_payload)
    return out_present[:count], out_payload[:count]


@njit(cache=True, nogil=True)
def _sort_two_digits(present_in, position_in, scratch_present, scratch_position, present, position) -> None:
    """(``present_in``, ``position_in``) (int32, presents below 2**24) sorted by present into
    (``present``, ``position``) (int64): two stable counting passes of 12 bits, both counted in one read."""
    low, high = np.zeros(1 << _DIGIT, np.int64), np.zeros(1 << _DIGIT, np.int64)
    mask = (1 << _DIGIT) - 1
    for k in range(len(present_in)):
        low[present_in[k] & mask] += 1
        high[(present_in[k] >> _DIGIT) & mask] += 1
    low_total, high_total = 0, 0
    for bucket in range(1 << _DIGIT):
        size = low[bucket]
        low[bucket] = low_total
        low_total += size
        size = high[bucket]
        high[bucket] = high_total
        high_total += size
    for k in range(len(present_in)):
        bucket = present_in[k] & mask
        scratch_present[low[bucket]] = present_in[k]
        scratch_position[low[bucket]] = position_in[k]
        low[bucket] += 1
    for k in range(len(present_in)):
        value = scratch_present[k]
        bucket = (value >> _DIGIT) & mask
        present[high[bucket]] = value
        position[high[bucket]] = scratch_position[k]
        high[bucket] += 1


def sort_moved(present_in: np.ndarray, position_in: np.ndarray, bits: int) -> tuple[np.ndarray, np.ndarray]:
    """(present flat int64, source position int64) of ``moved_voxels``' pairs (int32, unique
    presents below 2**bits), by increasing present: a least-significant-digit radix sort (grids
    of 2**24 voxels or fewer, as Cam4DOcc's 10.5 M; ``np.argsort`` beyond). The positions are a
    view of this thread's workspace, valid until the next call."""
    present, position = np.empty(len(present_in), np.int64), workspace("position", len(present_in), np.int64)
    if bits > 2 * _DIGIT:
        order = np.argsort(present_in)
        present[:], position[:] = present_in[order], position_in[order]
    else:
        _sort_two_digits(present_in, position_in, workspace("sorting_present", len(present_in), np.int32),
                         workspace("sorting_position", len(present_in), np.int32), present, position)
    return present, position


@njit(cache=True, nogil=True)
def fine_payloads(cls, movable, instance_ids, position, ignore, out_cls, out_instance, instance_of) -> int:
    """Payloads of resampled fine voxels into ``out_cls`` (uint8 M) and ``out_instance`` (uint16
    M): ``cls`` N uint8 source classes, ``movable`` bool 256 (class -> movable?),
    ``instance_ids`` uint16 (one per movable-class source voxel, in order), ``position`` M int64
    source positions; a movable class of no instance becomes ``ignore``; ``instance_of``: uint16 N
    scratch (each source voxel's instance). Returns the number of
    movable-class source voxels (the payloads are written only when it is len(instance_ids))."""
    padded = np.zeros(len(instance_ids) + 1, np.uint16)  # 0, then the ids: the i-th movable voxel takes padded[i]
    padded[1:] = instance_ids
    taken = 0
    for i in range(len(cls)):  # branch-free (an unpredictable branch per voxel costs more than the rest)
        is_movable = np.int64(movable[cls[i]])
        taken += is_movable
        instance_of[i] = padded[min(taken, len(instance_ids)) * is_movable]
    if taken != len(instance_ids):
        return taken
    for k in range(len(position)):
        source = position[k]
        value, instance = np.int64(cls[source]), instance_of[source]
        dropped = np.int64((instance == 0) & movable[value])  # a movable class of no instance
        out_cls[k] = value + (ignore - value) * dropped
        out_instance[k] = instance
    return taken


@njit(cache=True, nogil=True)
def task_labels(cls, label_of_class, movable, instance_ids, ignore, out) -> int:
    """Each source voxel's task label into ``out`` (uint8 N): ``label_of_class[cls[i]]``, or
    ``ignore`` for a movable class (``movable``: bool 256) of no instance. ``cls`` N uint8,
    ``instance_ids`` uint16, one per movable-class voxel in order (as ``fine_payloads``).
    Returns the number of movable-class voxels (``out`` is right only when it is len(instance_ids))."""
    for i in range(len(cls)):  # (vectorised)
        out[i] = label_of_class[cls[i]]
    taken = 0
    for i in range(len(cls)):  # the movable voxels, a few in ten
        if movable[cls[i]]:
            if taken >= len(instance_ids) or instance_ids[taken] == 0:
                out[i] = ignore
            taken += 1
    return taken


@njit(cache=True, nogil=True)
def delta_decode(delta, offsets, first, index) -> int:
    """``index`` (int64 or int32 M) = the running sum of ``delta`` (unsigned M) restarted at each
    frame's offset (int64 T + 1), plus the frame's ``first`` index (int64 T; all zeros when there
    is none). Returns the largest sum (int64; -1 when there is none): int32 ``index`` holds the
    sums only when it is below 2**31."""
    largest = np.int64(-1)
    for t in range(len(offsets) - 1):
        total = first[t]
        for k in range(offsets[t], offsets[t + 1]):
            total += delta[k]
            index[k] = total
        largest = max(largest, total)
    return largest


@njit(cache=True, nogil=True)
def varint_decode(data, offsets, first, index) -> tuple:
    """``delta_decode`` of gaps stored as LEB128 varints (``data`` uint8: 7 bits a byte, low
    group first, the high bit set on every byte but a value's last; ``io.sparse.varint_encode``):
    one value per entry of ``index``. Returns (largest sum as ``delta_decode``, bytes read), or
    (-1, -1) when ``data`` ends inside a value or a value takes more than 5 bytes (>= 2**35)."""
    largest, position, size = np.int64(-1), np.int64(0), np.int64(len(data))
    for t in range(len(offsets) - 1):
        total = first[t]
        k, end = offsets[t], offsets[t + 1]
        while k < end:
            # 8 values at once while even 5 bytes each stay inside ``data`` (no end test: 1.5x
            # faster), else one with the test
            block = end - k >= 8 and size - position >= 40
            if not block and position >= size:
                return np.int64(-1), np.int64(-1)
            for j in range(8 if block else 1):
                byte = np.int64(data[position])
                position += 1
                value, shift = byte & 127, 7
                while byte >= 128 and shift <= 28:  # (rare: gaps of 128 voxels or more)
                    if position >= size:
                        return np.int64(-1), np.int64(-1)
                    byte = np.int64(data[position])
                    position += 1
                    value |= (byte & 127) << shift
                    shift += 7
                if byte >= 128:  # a sixth byte
                    return np.int64(-1), np.int64(-1)
                total += value
                index[k + j] = total
            k += 8 if block else 1
        largest = max(largest, total)
    return largest, position


def warm_up() -> None:
    """Compile (or load from the cache) every kernel for the types the readers pass, on tiny
    inputs: a process that reads fine labels pays this once (~0.5 s with numba's import), not in
    its first sequence; call it before forking workers so that they inherit the compiled code."""
    flat = np.asarray([0, 1], np.int32)
    shape = np.asarray([2, 2, 2], np.int64)
    forward = np.asarray([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], np.float32)
    for writable in (True, False):  # (a key frame's flat indices are read-only, a built frame's not)
        flat = flat.copy()
        flat.flags.writeable = writable
        present, position = moved_voxels(flat, shape, shape, forward, np.full(3, -1, np.float32), forward,
                                         np.arange(2, dtype=np.int32), -1)
        _, position = sort_moved(present, position, 3)
        moved_voxels(flat, shape, shape, forward, np.full(3, -1, np.float32), forward, np.zeros(2, np.uint8), 0)
    cls = np.zeros(2, np.uint8)
    cls.flags.writeable = False  # (as io.fine.read_frame's)
    fine_payloads(cls, np.zeros(256, np.bool_), np.zeros(0, np.uint16), position, 255,
                  np.empty(len(position), np.uint8), np.empty(len(position), np.uint16), np.empty(2, np.uint16))
    label = np.empty(2, np.uint8)
    task_labels(cls, np.zeros(256, np.uint8), np.zeros(256, np.bool_), np.zeros(0, np.uint16), 255, label)
    for dtype in (np.uint8, np.uint16, np.uint32, np.int64):
        for writable in (True, False):  # (key frames' arrays are read-only, the others' writable)
            delta = np.zeros(2, dtype)
            delta.flags.writeable = writable
            for index_type in (np.int64, np.int32):  # (key frames' indices are int32)
                delta_decode(delta, np.asarray([0, 2], np.int64), np.zeros(1, np.int64), np.empty(2, index_type))
    for writable in (True, False):
        data = np.zeros(2, np.uint8)
        data.flags.writeable = writable
        for index_type in (np.int64, np.int32):
            varint_decode(data, np.asarray([0, 2], np.int64), np.zeros(1, np.int64), np.empty(2, index_type))
