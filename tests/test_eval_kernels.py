"""The compiled kernels behind eval give what the numpy formulations gave, and the fast .npz
reader what ``np.load`` reads (cam4docc/io/kernels.py, cam4docc/metrics/kernels.py, cam4docc/io/npz.py)."""

import zipfile

import numpy as np
import pytest

from cam4docc.errors import damaged_file_errors
from cam4docc.io.atomic import write_npz_deterministic
from cam4docc.io.npz import read_npz
from cam4docc.io.sparse import SparseFrames, delta_decode, varint_decode, varint_encode
from cam4docc.metrics.counts import MetricInputError, occupancy_and_held_counts, occupancy_counts_dense
from cam4docc.metrics.motion import held_present

SHAPE = (80, 70, 9)  # 50 400 voxels: one block of the count's scratch (metrics.kernels.BLOCK)


def _frames(rng, labels, num_frames=4, most=20_000, shape=SHAPE):
    frames = []
    for _ in range(num_frames):
        index = np.sort(rng.choice(int(np.prod(shape)), int(rng.integers(0, most)), replace=False))
        frames.append((index, {"label": rng.choice(np.asarray(labels, np.uint8), len(index))}))
    return SparseFrames.from_frames(shape, frames)


@pytest.mark.parametrize("shape", [SHAPE, (64, 64, 160)])  # the second spans 3 blocks of the count's scratch
def test_counts_and_held_counts_equal_the_dense_reference(shape):
    rng = np.random.default_rng(5)
    for _ in range(4):
        gt, pred = _frames(rng, [1, 2, 255, 3], shape=shape), _frames(rng, [1, 2, 0, 255], shape=shape)
        gt_dense, pred_dense = gt.to_dense("label", np.uint8, 0), pred.to_dense("label", np.uint8, 0)
        held_dense = held_present(pred).to_dense("label", np.uint8, 0)
        for classes in ([1], [1, 2], [2, 1, 3], [1, 255, 1]):  # (FREE, 0, is never a scored class)
            counts, held = occupancy_and_held_counts(gt, pred, classes)
            np.testing.assert_array_equal(counts, occupancy_counts_dense(gt_dense, pred_dense, classes))
            np.testing.assert_array_equal(held, occupancy_counts_dense(gt_dense, held_dense, classes))


def test_counts_refuse_unsorted_or_outside_predictions():
    gt = SparseFrames.from_frames(SHAPE, [(np.asarray([3, 9]), {"label": np.asarray([1, 2], np.uint8)})] * 2)
    for bad, message in (([5, 5], "strictly increasing"), ([7, 4], "strictly increasing"),
                         ([-1, 4], "outside"), ([4, int(np.prod(SHAPE))], "outside")):
        frames = [(np.asarray([1, 2]), {"label": np.ones(2, np.uint8)}),
                  (np.asarray(bad), {"label": np.ones(2, np.uint8)})]
        pred = SparseFrames(SHAPE, np.asarray([0, 2, 4]), np.concatenate([f[0] for f in frames]),
                            {"label": np.ones(4, np.uint8)})
        with pytest.raises(MetricInputError, match=f"prediction frame 1: .*{message}"):
            occupancy_and_held_counts(gt, pred, [1])


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.uint32])
def test_delta_decode_restarts_at_each_frame(dtype):
    delta = np.asarray([0, 1, 2, 0, 3, 0], dtype)
    offsets, first = np.asarray([0, 3, 3, 5, 6]), np.asarray([10, 0, 20, 7])
    np.testing.assert_array_equal(delta_decode(delta, offsets, first), [10, 11, 13, 20, 23, 7])
    np.testing.assert_array_equal(delta_decode(delta, offsets), [0, 1, 3, 0, 3, 0])


def test_read_npz_equals_np_load_and_names_damage(tmp_path):
    arrays = {"a/delta": np.arange(1000, dtype=np.uint16) % 7, "names": np.asarray(["x", "yz"]),
              "empty": np.zeros((0, 3), np.float32), "fortran": np.asfortranarray(np.arange(12.0).reshape(3, 4)),
              "scalar": np.asarray(3.5)}
    path = tmp_path / "f.npz"
    write_npz_deterministic(path, arrays)
    np.savez(tmp_path / "stored.npz", **arrays)  # (members stored, not deflated)
    for source in (path, tmp_path / "stored.npz"):
        read = read_npz(source)
        with np.load(source) as npz:
            assert sorted(read) == sorted(npz.files)
            for name in npz.files:
                np.testing.assert_array_equal(read[name], npz[name])
                assert read[name].dtype == npz[name].dtype and read[name].shape == npz[name].shape
                assert read[name].flags.writeable
    assert list(read_npz(path, lambda name: name.startswith("a/"))) == ["a/delta"]
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        member = archive.getinfo("a/delta.npy")
    assert member.compress_type == zipfile.ZIP_DEFLATED
    extra = int.from_bytes(data[member.header_offset + 28:member.header_offset + 30], "little")  # (local header's)
    data[member.header_offset + 30 + len(member.filename) + extra + member.compress_size // 2] ^= 0xFF  # deflate data
    damaged = tmp_path / "damaged.npz"
    damaged.write_bytes(bytes(data))
    with pytest.raises(damaged_file_errors()):
        read_npz(damaged)
    damaged.write_bytes(bytes(data[:100]))
    with pytest.raises(zipfile.BadZipFile):
        read_npz(damaged)


def test_delta_decode_into_int32_refuses_what_does_not_fit():
    delta, offsets = np.asarray([0, 5, 7], np.uint32), np.asarray([0, 3])
    decoded = delta_decode(delta, offsets, np.asarray([2**31 - 20]), np.int32)
    assert decoded.dtype == np.int32
    np.testing.assert_array_equal(decoded, [2**31 - 20, 2**31 - 15, 2**31 - 8])
    with pytest.raises(ValueError, match="does not fit int32"):
        delta_decode(delta, offsets, np.asarray([2**31 - 10]), np.int32)


def test_varint_gaps_round_trip_per_frame_and_refuse_bad_streams():
    values = np.asarray([0, 1, 127, 128, 300, 2**14 - 1, 2**14, 2**21, 2**28, 2**32 - 1, 2**35 - 1, 5, 0, 9], np.int64)
    data = varint_encode(values)
    assert data.dtype == np.uint8 and len(data) == 1 + 1 + 1 + 2 + 2 + 2 + 3 + 4 + 5 + 5 + 5 + 1 + 1 + 1
    offsets, first = np.asarray([0, 11, 11, 14]), np.asarray([4, 0, 2**40])
    expected = np.concatenate([4 + np.cumsum(values[:11]), 2**40 + np.cumsum(values[11:])])
    np.testing.assert_array_equal(varint_decode(data, offsets, first), expected)
    rng = np.random.default_rng(3)  # long frames: the 8-value blocks, and the tested tail
    gaps = np.where(rng.random(10_003) < 0.9, rng.integers(0, 128, 10_003), rng.integers(0, 2**30, 10_003))
    offsets = np.asarray([0, 4_000, 4_001, 10_003])
    expected = np.concatenate([np.cumsum(gaps[lo:hi]) for lo, hi in zip(offsets[:-1], offsets[1:])])
    np.testing.assert_array_equal(varint_decode(varint_encode(gaps), offsets), expected)
    with pytest.raises(ValueError, match="below 2"):
        varint_encode([2**35])
    for bad in (data[:-1], data[:-2], np.concatenate([data, [1]]).astype(np.uint8),  # truncated, one byte too many
                np.concatenate([[255] * 5, [1], data[1:]]).astype(np.uint8)):  # a value of six bytes
        with pytest.raises(ValueError, match="do not hold"):
            varint_decode(bad, np.asarray([0, 14]))
    with pytest.raises(ValueError, match="does not fit int32"):
        varint_decode(varint_encode([0, 2**31]), np.asarray([0, 2]), dtype=np.int32)


def test_sparse_frames_and_key_frames_written_before_the_varints_still_read(tmp_path):
    """Files whose indices are ``delta`` in the smallest unsigned type (the format before ``gaps``)."""
    from cam4docc.geometry import VoxelGrid
    from cam4docc.io.fine import FineFrame, clear_frame_cache, read_frame, write_frame

    frames = SparseFrames.from_frames(SHAPE, [(np.asarray([3, 9, 700]), {"label": np.ones(3, np.uint8)}),
                                              (np.zeros(0, np.int64), {"label": np.zeros(0, np.uint8)})])
    arrays = frames.encode("x")
    assert "x/gaps" in arrays and "x/delta" not in arrays
    legacy = {**{k: v for k, v in arrays.items() if k != "x/gaps"}, "x/delta": np.asarray([0, 6, 691], np.uint16)}
    for stored in (arrays, legacy):
        decoded = SparseFrames.decode(stored, "x", SHAPE)
        np.testing.assert_array_equal(decoded.index, frames.index)
        np.testing.assert_array_equal(decoded.offsets, frames.offsets)
    grid = VoxelGrid((0.0, 0.0, 0.0), (8.0, 7.0, 0.9), 0.1)
    path = tmp_path / "frame.npz"
    write_frame(path, FineFrame(grid, np.asarray([3, 9, 700]), np.asarray([1, 2, 3], np.uint8)))
    with np.load(path) as npz:
        arrays = {name: npz[name] for name in npz.files}
    assert "gaps" in arrays
    arrays["delta"] = np.asarray([0, 6, 691], np.uint16)
    del arrays["gaps"]
    write_npz_deterministic(path, arrays)
    clear_frame_cache()
    np.testing.assert_array_equal(read_frame(path).flat, [3, 9, 700])


def test_npz_members_deflated_only_where_it_pays(tmp_path):
    rng = np.random.default_rng(0)
    arrays = {"noise": rng.integers(0, 256, 100_000).astype(np.uint8),
              "runs": np.repeat(np.arange(100, dtype=np.uint8), 1000)}
    path = tmp_path / "f.npz"
    write_npz_deterministic(path, arrays)
    with zipfile.ZipFile(path) as archive:
        types = {info.filename: info.compress_type for info in archive.infolist()}
    assert types == {"noise.npy": zipfile.ZIP_STORED, "runs.npy": zipfile.ZIP_DEFLATED}
    with np.load(path) as npz:
        for name, value in arrays.items():
            np.testing.assert_array_equal(npz[name], value)
    first = path.read_bytes()
    write_npz_deterministic(path, arrays)
    assert path.read_bytes() == first
