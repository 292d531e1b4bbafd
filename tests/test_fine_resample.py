"""Fine labels move into the present frame by inverse mapping: exact, closed, classes kept."""

import numpy as np
import pytest
from scipy import ndimage

from cam4docc import geometry
from cam4docc.io.fine import resample_to_present

GRID = geometry.VoxelGrid((-6.0, -6.0, -2.0), (6.0, 6.0, 2.0), 0.2)  # 60 x 60 x 20


def _transform(yaw_degrees, translation=(0.3137, -0.1729, 0.0471), tilt=0.0):  # no voxel-boundary ties
    rotation = geometry.yaw_to_matrix(np.radians(yaw_degrees)) @ geometry.quaternion_to_matrix(
        [np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0])
    return geometry.make_transform(rotation, translation)


def _brute_force(grid, source, occupied_cls, present_from_source):
    """Every present voxel, its centre moved back into the source grid: the dense reference."""
    every = np.arange(grid.num_voxels)
    points = geometry.transform_points(geometry.invert_transform(present_from_source), grid.flat_to_centre(every))
    index = source.point_to_index(points)
    inside = source.in_range(index)
    cls = np.zeros(grid.num_voxels, np.uint8)
    cls[every[inside]] = occupied_cls.reshape(-1)[source.flatten(index[inside])]
    return cls


def _resampled(flat, cls, present_from_source, source=GRID):
    present, position = resample_to_present(GRID, source, flat, present_from_source)
    dense = np.zeros(GRID.num_voxels, np.uint8)
    dense[present] = cls[position]
    return present, dense


@pytest.mark.parametrize("yaw, tilt", [(0.0, 0.0), (3.0, 0.0), (17.0, 0.02), (30.0, -0.05), (45.0, 0.0), (-128.0, 0.1)])
def test_inverse_mapping_equals_the_dense_reference(yaw, tilt):
    rng = np.random.default_rng(int(yaw * 10) % 97)
    dense = np.where(rng.random(GRID.num_voxels) < 0.2, rng.choice([4, 11, 15], GRID.num_voxels), 0).astype(np.uint8)
    flat = np.flatnonzero(dense)
    transform = _transform(yaw, tilt=tilt)
    present, resampled = _resampled(flat, dense[flat], transform)
    assert np.all(np.diff(present) > 0)
    np.testing.assert_array_equal(resampled, _brute_force(GRID, GRID, dense, transform))


def test_finer_source_voxels_and_identity():
    fine = geometry.VoxelGrid((-6.0, -6.0, -2.0), (6.0, 6.0, 2.0), 0.1)
    rng = np.random.default_rng(3)
    dense = np.where(rng.random(fine.num_voxels) < 0.3, 7, 0).astype(np.uint8)
    flat = np.flatnonzero(dense)
    transform = _transform(11.0)
    _, resampled = _resampled(flat, dense[flat], transform, source=fine)
    np.testing.assert_array_equal(resampled, _brute_force(GRID, fine, dense, transform))
    same, position = resample_to_present(GRID, GRID, flat[flat < GRID.num_voxels], np.eye(4))
    np.testing.assert_array_equal(same, flat[flat < GRID.num_voxels])
    with pytest.raises(ValueError, match="larger"):
        resample_to_present(fine, GRID, flat[:10], np.eye(4))


def _forward(flat, present_from_source):
    """The old way, for comparison: move each voxel centre and bin it."""
    index = GRID.point_to_index(geometry.transform_points(present_from_source, GRID.flat_to_centre(flat)))
    return np.unique(GRID.flatten(index[GRID.in_range(index)]))


@pytest.mark.parametrize("yaw", [3.0, 10.0, 20.0, 30.0])
def test_a_dense_rotated_plane_stays_closed(yaw):
    """A full ground plane, rotated: every present column whose centre comes from inside the
    source plane holds exactly one voxel (the forward mapping leaves empty columns)."""
    ijk = np.stack(np.meshgrid(np.arange(60), np.arange(60), [9], indexing="ij"), -1).reshape(-1, 3)
    flat = GRID.flatten(ijk)
    transform = _transform(yaw, translation=(0.31, -0.13, 0.0))
    present, cls = _resampled(flat, np.full(len(flat), 11, np.uint8), transform)
    columns = np.bincount(present // GRID.shape[2], minlength=60 * 60)
    centres = GRID.index_to_centre(np.stack(np.meshgrid(np.arange(60), np.arange(60), [9], indexing="ij"), -1)
                                   .reshape(-1, 3))
    back = GRID.point_to_index(geometry.transform_points(geometry.invert_transform(transform), centres))
    inside = np.all((back[:, :2] >= 1) & (back[:, :2] < 59), axis=1)  # one voxel clear of the grid's edge
    assert np.all(columns[inside] == 1) and set(np.unique(cls[present])) == {11}
    forward = np.bincount(_forward(flat, transform) // GRID.shape[2], minlength=60 * 60)
    assert np.any(forward[inside] == 0)  # the holes that inverse mapping closes


@pytest.mark.parametrize("yaw", [10.0, 30.0])
def test_rotated_box_shells_stay_closed_and_keep_their_classes(yaw):
    """Two one-voxel-thick hollow boxes (walls car, roof and floor manmade): after the move, the
    free space inside each is still cut off from the outside (6-connected), every wall voxel
    keeps its source class."""
    dense = np.zeros(GRID.shape, np.uint8)
    for lo, hi in (((10, 12, 4), (30, 26, 14)), ((36, 34, 6), (52, 50, 12))):
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        dense[x0:x1 + 1, y0:y1 + 1, z0:z1 + 1] = 4
        dense[x0:x1 + 1, y0:y1 + 1, [z0, z1]] = 15
        dense[x0 + 1:x1, y0 + 1:y1, z0 + 1:z1] = 0
    flat = np.flatnonzero(dense)
    transform = _transform(yaw, translation=(0.23, 0.41, 0.0), tilt=0.01)
    present, resampled = _resampled(flat, dense.reshape(-1)[flat], transform)
    free, count = ndimage.label(resampled.reshape(GRID.shape) == 0)
    assert count == 3  # outside + the inside of each box
    np.testing.assert_array_equal(resampled, _brute_force(GRID, GRID, dense, transform))  # classes kept
    forward = np.zeros(GRID.num_voxels, bool)
    forward[_forward(flat, transform)] = True
    assert ndimage.label(~forward.reshape(GRID.shape))[1] < 3  # moved forward, the shells leak


@pytest.mark.parametrize("shape_grid", [
    geometry.VoxelGrid((-1.3, -0.7, -0.3), (1.3, 0.7, 0.3), 0.1),  # 26 x 14 x 6: planes of 84 voxels
    geometry.VoxelGrid((-40.0, -0.2, -0.2), (40.0, 0.2, 0.2), 0.2),  # 400 x 2 x 2: the division estimates' worst
])
def test_odd_grid_shapes_and_int32_key_frames(tmp_path, shape_grid):
    """The move decodes each flat index to (x, y, z) in 32 bits: any grid shape, and a key frame
    read back (int32 indices) moves as its int64 indices do."""
    from cam4docc.io.fine import FineFrame, read_frame, write_frame

    rng = np.random.default_rng(1)
    dense = np.where(rng.random(shape_grid.num_voxels) < 0.3, 9, 0).astype(np.uint8)
    flat = np.flatnonzero(dense)
    transform = _transform(13.0, translation=(0.0313, 0.0071, 0.0))
    present, position = resample_to_present(shape_grid, shape_grid, flat, transform)
    moved = np.zeros(shape_grid.num_voxels, np.uint8)
    moved[present] = dense[flat][position]
    np.testing.assert_array_equal(moved, _brute_force(shape_grid, shape_grid, dense, transform))
    write_frame(tmp_path / "frame.npz", FineFrame(shape_grid, flat, dense[flat]))
    frame = read_frame(tmp_path / "frame.npz")
    assert frame.flat.dtype == np.int32
    np.testing.assert_array_equal(frame.flat, flat)
    again = resample_to_present(shape_grid, shape_grid, frame.flat, transform)
    np.testing.assert_array_equal(again[0], present)
    np.testing.assert_array_equal(again[1], position)
