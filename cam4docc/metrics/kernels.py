"""Compiled (numba) confusion counts of sparse frames: one pass over each frame's voxels.

``count_frames`` gives exactly what ``counts.occupancy_counts`` computed with numpy passes
(the blocked lookup of ``values_at`` and one mask per class), and in the same pass the counts of
the forecast's own t = 0 frame held still (``metrics.motion``), which share each ground-truth
frame's scatter: ~25 ms of CPU per task-4 sequence in numpy, a few compiled
(``benchmarks/bench_eval.py``). Why numba: see ``cam4docc.io.kernels``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Voxels per block of the scatter/gather: its 256 KiB scratch array stays in the L2 cache.
BLOCK = 1 << 18
#: ``count_frames``' status codes (plus 4 t for the frame t): a prediction frame whose voxel
#: indices leave the grid, or are not strictly increasing.
OUTSIDE, UNSORTED = 1, 2
#: ``count_unordered_frames``' status for a ground-truth voxel outside the grid.
GT_OUTSIDE = -1


@njit(cache=True, nogil=True)
def _gather(index, label, code, lo, hi, block_start, block_end, scratch, confusion, last, num_voxels):
    """Count (predicted code, ground-truth code in ``scratch``) of ``index[lo:]`` below
    ``block_end`` into ``confusion`` (4 x codes x codes); returns (the next position, status)."""
    k = lo
    while k < hi and index[k] < block_end:
        flat = index[k]
        if flat <= last:
            return k, UNSORTED
        if flat >= num_voxels:
            return k, OUTSIDE
        confusion[k & 3, code[label[k]], scratch[flat - block_start]] += 1  # 4 copies: no store-to-load stall
        last = flat
        k += 1
    return k, 0


@njit(cache=True, nogil=True)
def _count_frame(gt_index, gt_label, pred_index, pred_label, held_index, held_label, code, num_voxels, scratch,
                 gt_histogram, confusion, held_confusion) -> int:
    """One frame: ``gt_histogram`` (codes) of the ground-truth labels' codes (``code``: uint8 256,
    label -> code), ``confusion`` (4 x codes x codes, predicted x ground truth, summed over the first
    axis; unlisted ground truth is code 0) of the prediction and ``held_confusion`` of the held
    frame. Returns 0 or a status code."""
    g, p, h = 0, 0, 0
    pred_last, held_last = np.int64(-1), np.int64(-1)
    if len(pred_index) and (pred_index[0] < 0 or pred_index[-1] >= num_voxels):
        return OUTSIDE  # (checked first, as check_frame_index does)
    while g < len(gt_index) or p < len(pred_index) or h < len(held_index):
        nearest = num_voxels + BLOCK
        if g < len(gt_index):
            nearest = min(nearest, gt_index[g])
        if p < len(pred_index):
            nearest = min(nearest, max(pred_index[p], pred_last + 1))
        if h < len(held_index):
            nearest = min(nearest, max(held_index[h], held_last + 1))
        block_start = nearest - nearest % BLOCK
        block_end = block_start + BLOCK
        first = g
        while g < len(gt_index) and gt_index[g] < block_end:
            value = code[gt_label[g]]
            scratch[gt_index[g] - block_start] = value
            gt_histogram[g & 3, value] += 1
            g += 1
        p, status = _gather(pred_index, pred_label, code, p, len(pred_index), block_start, block_end, scratch,
                            confusion, pred_last, num_voxels)
        if p > 0:
            pred_last = pred_index[p - 1]
        if status == 0:
            h, status = _gather(held_index, held_label, code, h, len(held_index), block_start, block_end, scratch,
                                held_confusion, held_last, num_voxels)
            if h > 0:
                held_last = held_index[h - 1]
        for k in range(first, g):
            scratch[gt_index[k] - block_start] = code[0]
        if status != 0:
            return status
    return 0


@njit(cache=True, nogil=True)
def _class_counts(matrix, held_matrix, gt_total, classes, code, t, counts, held_counts) -> None:
    """Frame t's (intersection, predicted, ground truth) voxels of each of ``classes`` into
    ``counts`` / ``held_counts`` (3 x classes x T) from the code x code confusion matrices of the
    forecast and of its held present (the last code, ignore, not counted as predicted) and the
    ground truth's code histogram ``gt_total``."""
    num_codes = matrix.shape[1]
    for c in range(len(classes)):
        k = code[classes[c]]
        counts[0, c, t], held_counts[0, c, t] = matrix[k, k], held_matrix[k, k]
        counts[1, c, t] = matrix[k].sum() - matrix[k, num_codes - 1]
        held_counts[1, c, t] = held_matrix[k].sum() - held_matrix[k, num_codes - 1]
        counts[2, c, t] = held_counts[2, c, t] = gt_total[k]


@njit(cache=True, nogil=True)
def count_frames(gt_offsets, gt_index, gt_label, pred_offsets, pred_index, pred_label, held_frame, classes,
                 ignore, num_voxels, counts, held_counts) -> int:
    """Confusion counts of every frame t into ``counts`` (int64 3 x C x T: intersection, predicted
    less the ground truth's IGNORE voxels, ground truth; as ``occupancy_counts``) and, when
    ``held_frame`` >= 0, those of the prediction's frame ``held_frame`` against every frame into
    ``held_counts``. Labels uint8 (``ignore``: the ground truth's IGNORE); indices int64 sorted per
    frame; ``classes`` int64 C. Returns 0, or 4 t + status for the first bad prediction frame t
    (``OUTSIDE``, ``UNSORTED``)."""
    code = np.zeros(256, np.uint8)  # label -> 0 (not scored), 1 + its first place in classes, or the last: ignore
    num_codes = len(classes) + 2
    for c in range(len(classes) - 1, -1, -1):
        code[classes[c]] = 1 + c
    code[ignore] = num_codes - 1
    scratch = np.full(BLOCK, code[0], np.uint8)  # an unlisted ground-truth voxel is FREE (0)
    empty_index, empty_label = pred_index[:0], pred_label[:0]
    for t in range(len(gt_offsets) - 1):
        gt_lo, gt_hi = gt_offsets[t], gt_offsets[t + 1]
        lo, hi = pred_offsets[t], pred_offsets[t + 1]
        held_index, held_label = empty_index, empty_label
        if held_frame >= 0:
            held_index = pred_index[pred_offsets[held_frame]:pred_offsets[held_frame + 1]]
            held_label = pred_label[pred_offsets[held_frame]:pred_offsets[held_frame + 1]]
        gt_histogram = np.zeros((4, num_codes), np.int64)
        confusion = np.zeros((4, num_codes, num_codes), np.int64)
        held_confusion = np.zeros((4, num_codes, num_codes), np.int64)
        status = _count_frame(gt_index[gt_lo:gt_hi], gt_label[gt_lo:gt_hi], pred_index[lo:hi], pred_label[lo:hi],
                              held_index, held_label, code, num_voxels, scratch, gt_histogram, confusion,
                              held_confusion)
        if status != 0:
            return 4 * t + status
        gt_total, matrix, held_matrix = gt_histogram.sum(axis=0), confusion.sum(axis=0), held_confusion.sum(axis=0)
        _class_counts(matrix, held_matrix, gt_total, classes, code, t, counts, held_counts)
    return 0


#: Codes ``count_unordered_frames`` can pack into 4 bits (a prediction's and the held frame's).
MAX_PACKED_CODES = 16


@njit(cache=True, nogil=True)
def _scatter_packed(index, label, code, packed, bits, num_voxels, histogram) -> tuple:
    """Each voxel's code ``code[label[k]]`` ORed into ``packed`` (``bits`` 2 or 4 bits a voxel,
    8 / bits voxels a byte, all zero there before) for a frame whose indices must be strictly
    increasing and in the grid; the codes counted in ``histogram`` (4 x codes, summed over the
    first axis). Returns (voxels written, 0 or a status code: ``OUTSIDE``, ``UNSORTED``)."""
    per_byte = 2 if bits == 2 else 1  # log2 of the voxels a byte holds (bits 2 or 4)
    if len(index) and (index[0] < 0 or index[-1] >= num_voxels):
        return 0, OUTSIDE  # (checked first, as _count_frame does)
    disorder = 0
    for k in range(1, len(index)):  # (vectorised: the common, valid frame then needs no branch below)
        disorder += index[k] <= index[k - 1]
    last = np.int64(-1)
    for k in range(len(index)):
        flat = np.int64(index[k])
        if disorder:  # (the first bad voxel in order, as _count_frame finds it)
            if flat <= last:
                return k, UNSORTED
            if flat >= num_voxels:
                return k, OUTSIDE
            last = flat
        value = code[label[k]]
        packed[flat >> per_byte] |= value << ((flat & ((1 << per_byte) - 1)) * bits)
        histogram[k & 3, value] += 1  # 4 copies: no store-to-load stall
    return len(index), 0


@njit(cache=True, nogil=True)
def _clear_packed(index, packed, bits) -> None:
    """``packed`` zeroed again after ``_scatter_packed`` of ``index``: byte by byte when the frame
    is small, else at once."""
    if len(index) * 16 < len(packed):
        per_byte = 2 if bits == 2 else 1
        for k in range(len(index)):
            packed[index[k] >> per_byte] = 0
    else:
        packed[:] = 0


@njit(cache=True, nogil=True)
def _gather_pairs(gt_index, gt_label, pred_packed, held_packed, code, bits, num_codes, joint) -> None:
    """Each ground-truth voxel counted in ``joint`` (4 x pairs x codes, summed over the first
    axis) by its (prediction, held) code pair, read from the packed arrays, and its own code."""
    per_byte, mask = (2 if bits == 2 else 1), (1 << bits) - 1
    for k in range(len(gt_index)):
        flat = np.int64(gt_index[k])
        byte, shift = flat >> per_byte, (flat & ((1 << per_byte) - 1)) * bits
        pair = ((pred_packed[byte] >> shift) & mask) * num_codes + ((held_packed[byte] >> shift) & mask)
        joint[k & 3, pair, code[gt_label[k]]] += 1


@njit(cache=True, nogil=True)
def count_unordered_frames(gt_offsets, gt_index, gt_label, pred_offsets, pred_index, pred_label, held, classes,
                           ignore, num_voxels, pred_packed, held_packed, counts, held_counts) -> int:
    """``count_frames`` of a ground truth whose frames list their voxels in no particular order
    (each once, inside the grid; ``gt_index`` int32 or int64) and a prediction sorted per frame
    (``pred_index`` int64 or int32), its frame 0 held still when ``held``. ``pred_packed`` /
    ``held_packed`` (uint8, all zeros, and left so; ``packed_bits(len(classes))`` bits a voxel):
    each prediction frame's codes and the held frame's are packed into them (2 bits a voxel for
    up to 2 classes: 2.6 MB on Cam4DOcc's grid, so they stay in the caches), read at the ground
    truth's voxels and cleared again, so the ground truth needs no order. At most
    ``MAX_PACKED_CODES - 2`` classes. Returns 0, 4 t + status as ``count_frames``, or
    ``GT_OUTSIDE`` (-1) when a ground-truth voxel lies outside the grid."""
    lowest, highest = num_voxels, -1
    for k in range(len(gt_index)):  # (vectorised)
        lowest, highest = min(lowest, gt_index[k]), max(highest, gt_index[k])
    if len(gt_index) and (lowest < 0 or highest >= num_voxels):
        return GT_OUTSIDE
    code = np.zeros(256, np.uint8)  # as count_frames: 0 not scored, 1 + place in classes, the last: ignore
    num_codes = len(classes) + 2
    for c in range(len(classes) - 1, -1, -1):
        code[classes[c]] = 1 + c
    code[ignore] = num_codes - 1
    free = code[0]  # the code of a ground-truth voxel that is not listed
    bits = 2 if num_codes <= 4 else 4
    held = held and len(pred_offsets) > 1
    held_histogram = np.zeros((4, MAX_PACKED_CODES), np.int64)
    if held:
        written, status = _scatter_packed(pred_index[pred_offsets[0]:pred_offsets[1]],
                                          pred_label[pred_offsets[0]:pred_offsets[1]], code, held_packed, bits,
                                          num_voxels, held_histogram)
        if status != 0:
            _clear_packed(pred_index[pred_offsets[0]:pred_offsets[0] + written], held_packed, bits)
            return status  # (frame 0)
    held_index = pred_index[pred_offsets[0]:pred_offsets[1]] if held else pred_index[:0]
    held_predicted = held_histogram.sum(axis=0)
    for t in range(len(gt_offsets) - 1):
        lo, hi = pred_offsets[t], pred_offsets[t + 1]
        frame_is_held = held and t == 0  # (its codes are in held_packed already: not packed twice)
        pred_histogram = held_histogram.copy() if frame_is_held else np.zeros((4, MAX_PACKED_CODES), np.int64)
        if not frame_is_held:
            written, status = _scatter_packed(pred_index[lo:hi], pred_label[lo:hi], code, pred_packed, bits,
                                              num_voxels, pred_histogram)
            if status != 0:
                _clear_packed(pred_index[lo:lo + written], pred_packed, bits)
                _clear_packed(held_index, held_packed, bits)
                return 4 * t + status
        joint = np.zeros((4, num_codes * num_codes, num_codes), np.int64)  # (pred, held code), gt code; 4 copies
        _gather_pairs(gt_index[gt_offsets[t]:gt_offsets[t + 1]], gt_label[gt_offsets[t]:gt_offsets[t + 1]],
                      held_packed if frame_is_held else pred_packed, held_packed, code, bits, num_codes, joint)
        if not frame_is_held:
            _clear_packed(pred_index[lo:hi], pred_packed, bits)
        pairs, predicted = joint.sum(axis=0), pred_histogram.sum(axis=0)
        gt_total = pairs.sum(axis=0)
        matrix = np.zeros((num_codes, num_codes), np.int64)  # predicted x ground-truth code, as count_frames'
        held_matrix = np.zeros((num_codes, num_codes), np.int64)
        for pair in range(num_codes * num_codes):
            for g in range(num_codes):
                matrix[pair // num_codes, g] += pairs[pair, g]
                held_matrix[pair % num_codes, g] += pairs[pair, g]
        for c in range(num_codes):  # the predicted voxels where the ground truth lists none
            matrix[c, free] += predicted[c] - matrix[c].sum()
            held_matrix[c, free] += held_predicted[c] - held_matrix[c].sum()
        _class_counts(matrix, held_matrix, gt_total, classes, code, t, counts, held_counts)
    _clear_packed(held_index, held_packed, bits)
    return 0


def packed_bits(num_classes: int) -> int:
    """Bits a voxel takes in ``count_unordered_frames``' packed arrays for ``num_classes`` classes."""
    return 2 if num_classes + 2 <= 4 else 4


def warm_up() -> None:
    """Compile (or load from the cache) the counts on tiny inputs, for the types eval passes
    (``io.kernels.warm_up``): a forecast's labels read-only, its indices int64 or int32."""
    offsets, index, label = np.asarray([0, 1], np.int64), np.zeros(1, np.int64), np.ones(1, np.uint8)
    read_only = label.copy()
    read_only.flags.writeable = False
    counts = np.zeros((3, 1, 1), np.int64)
    for pred_label in (label, read_only):
        count_frames(offsets, index, label, offsets, index, pred_label, 0, np.ones(1, np.int64), 255, 1, counts,
                     counts.copy())
        for pred_index in (index, index.astype(np.int32)):
            count_unordered_frames(offsets, index.astype(np.int32), label, offsets, pred_index, pred_label, True,
                                   np.ones(1, np.int64), 255, 1, np.zeros(1, np.uint8), np.zeros(1, np.uint8),
                                   counts, counts.copy())
