import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cam4docc import geometry as geo

finite = st.floats(-100, 100, allow_nan=False, allow_infinity=False)
quaternions = st.tuples(*[st.floats(-1, 1, allow_nan=False) for _ in range(4)]).filter(
    lambda q: np.linalg.norm(q) > 0.1
)


@given(quaternions, st.tuples(finite, finite, finite))
@settings(max_examples=200, deadline=None)
def test_inverse_after_transform_is_identity(q, t):
    transform = geo.make_transform(q, t)
    np.testing.assert_allclose(geo.invert_transform(transform) @ transform, np.eye(4), atol=1e-9)
    points = np.array([[1.0, 2.0, 3.0], [-4.0, 0.5, 9.0]])
    back = geo.transform_points(geo.invert_transform(transform), geo.transform_points(transform, points))
    np.testing.assert_allclose(back, points, atol=1e-9)


@given(quaternions)
@settings(max_examples=200, deadline=None)
def test_rotations_stay_orthonormal_and_round_trip(q):
    r = geo.quaternion_to_matrix(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(geo.quaternion_to_matrix(geo.matrix_to_quaternion(r)), r, atol=1e-9)
    composed = geo.compose(geo.make_transform(r, [0, 0, 0]), geo.make_transform(r.T, [0, 0, 0]))
    np.testing.assert_allclose(composed, np.eye(4), atol=1e-12)


@given(st.lists(st.tuples(st.integers(0, 511), st.integers(0, 511), st.integers(0, 39)), min_size=1, max_size=50))
def test_index_centre_index_round_trip(indices):
    grid = geo.VoxelGrid()
    index = np.array(indices)
    np.testing.assert_array_equal(grid.point_to_index(grid.index_to_centre(index)), index)
    np.testing.assert_array_equal(grid.unflatten(grid.flatten(index)), index)
    assert grid.in_range(index).all()


def test_grid_defaults_and_errors():
    grid = geo.VoxelGrid()
    assert grid.shape == (512, 512, 40)
    np.testing.assert_allclose(grid.index_to_centre([[0, 0, 0]]), [[-51.1, -51.1, -4.9]])
    assert grid.coarsen(4).shape == (128, 128, 10)
    assert not grid.in_range(np.array([[512, 0, 0], [-1, 0, 0]])).any()
    with pytest.raises(geo.GeometryError):
        geo.VoxelGrid((0, 0, 0), (1, 1, 1), 0.3)


def test_make_transform_rejects_non_rotations_and_nan():
    with pytest.raises(geo.GeometryError, match="not a rotation"):
        geo.make_transform(np.diag([1.0, 1.0, -1.0]), [0, 0, 0])
    with pytest.raises(geo.GeometryError):
        geo.make_transform([1, 0, 0, 0], [np.nan, 0, 0])
    with pytest.raises(geo.GeometryError):
        geo.quaternion_to_matrix([0, 0, 0, 0])
    with pytest.raises(geo.GeometryError, match="ego_pose tok"):
        geo.pose_record_to_transform({"token": "tok", "rotation": [0, 0, 0, 0], "translation": [0, 0, 0]}, "ego_pose")


def test_nuscenes_chain_matches_pyquaternion():
    from pyquaternion import Quaternion

    ego = {"rotation": list(Quaternion(axis=[0, 0, 1], angle=0.7)), "translation": [100.0, 50.0, 0.0]}
    calib = {"rotation": list(Quaternion(axis=[1, 0, 0], angle=-np.pi / 2)), "translation": [1.5, 0.0, 1.8]}
    point = np.array([[1.0, 2.0, 10.0]])
    expected = Quaternion(ego["rotation"]).rotate(Quaternion(calib["rotation"]).rotate(point[0]) + calib["translation"])
    expected = expected + ego["translation"]
    np.testing.assert_allclose(geo.transform_points(geo.global_from_sensor(ego, calib), point)[0], expected)


def test_yaw_interpolation_takes_the_shorter_arc():
    assert geo.interpolate_yaw(np.pi - 0.1, -np.pi + 0.1, 0.5) == pytest.approx(-np.pi, abs=1e-9)
    assert geo.interpolate_yaw(0.2, 0.4, 0.5) == pytest.approx(0.3)
    assert geo.matrix_to_yaw(geo.yaw_to_matrix(1.2)) == pytest.approx(1.2)


def test_pose_vector():
    t = geo.make_transform(geo.yaw_to_matrix(0.3), [1, 2, 3])
    np.testing.assert_allclose(geo.transform_to_pose_vector(t), [1, 2, 3, 0, 0, 0.3], atol=1e-12)


def test_box_corners_and_points_in_box():
    rotation = geo.yaw_to_matrix(np.pi / 2)
    corners = geo.box_corners([0, 0, 0], [2.0, 4.0, 1.0], rotation)  # length 4 along global y
    np.testing.assert_allclose(np.abs(corners).max(axis=0), [1.0, 2.0, 0.5])
    points = np.array([[0.0, 1.9, 0.0], [1.9, 0.0, 0.0], [0.0, 0.0, 0.6]])
    np.testing.assert_array_equal(geo.points_in_box(points, [0, 0, 0], [2.0, 4.0, 1.0], rotation), [True, False, False])


def test_voxels_in_box_matches_brute_force():
    grid = geo.VoxelGrid((-4, -4, -2), (4, 4, 2), 0.2)
    centre, size, rotation = np.array([0.33, -0.71, 0.1]), np.array([1.3, 3.1, 1.2]), geo.yaw_to_matrix(0.4)
    all_index = grid.unflatten(np.arange(grid.num_voxels))
    brute = np.flatnonzero(geo.points_in_box(grid.index_to_centre(all_index), centre, size, rotation))
    np.testing.assert_array_equal(grid.voxels_in_box(centre, size, rotation), brute)
    hull = grid.voxels_in_box(centre, size, rotation, mode="hull")
    assert set(brute) <= set(hull.tolist()) and len(hull) > len(brute)
    # a box entirely outside the grid covers nothing
    assert len(grid.voxels_in_box([100, 0, 0], size, rotation)) == 0


def test_box_sample_points_fill_the_box():
    centre, size, rotation = np.array([1.0, -2.0, 0.5]), np.array([1.5, 4.0, 2.0]), geo.yaw_to_matrix(0.7)
    points = geo.box_sample_points(centre, size, rotation, per_axis=4)
    assert points.shape == (64, 3)
    assert geo.points_in_box(points, centre, size, rotation).all()
    np.testing.assert_allclose(points.mean(axis=0), centre, atol=1e-12)
    local = (points - centre) @ rotation  # extent along the box's length axis is 3/4 of l
    np.testing.assert_allclose(np.ptp(local, axis=0), [3.0, 1.125, 1.5])
    np.testing.assert_allclose(geo.box_sample_points(centre, size, rotation, per_axis=1), [centre])
    with pytest.raises(geo.GeometryError):
        geo.box_sample_points(centre, size, rotation, per_axis=0)


def test_ray_box_intersection_matches_ray_marching():
    rng = np.random.default_rng(0)
    for _ in range(8):
        centre = rng.uniform(-5, 5, 3)
        size = rng.uniform(0.5, 4, 3)
        rotation = geo.yaw_to_matrix(rng.uniform(-np.pi, np.pi))
        origin = rng.uniform(-12, 12, 3)
        if geo.points_in_box(origin[None], centre, size, rotation)[0]:
            continue
        directions = rng.normal(size=(60, 3))
        directions[:30] = centre - origin + rng.normal(scale=1.0, size=(30, 3))  # many hits
        t, face, local = geo.ray_box_intersection(origin, directions, centre, size, rotation)
        steps = np.linspace(0, 40, 40001)  # slow reference: march along each ray
        for i in range(len(directions)):
            inside = geo.points_in_box(origin + steps[:, None] * directions[i], centre, size, rotation)
            if not inside.any():  # a miss, or a chord shorter than the marching step
                assert np.isinf(t[i]) or geo.points_in_box(
                    (origin + t[i] * directions[i])[None], centre, size, rotation, margin=1e-9
                )[0]
                continue
            first = steps[np.argmax(inside)]
            # the marching step is 1e-3: measured |t - first| up to 0.997e-3 (numpy float64, seed 0); two
            # steps absorb a sample on a face that another CPU's rounding puts on the other side
            assert t[i] == pytest.approx(first, abs=2e-3)
            w, l, h = size
            half = np.array([l, w, h]) / 2
            axis, positive = divmod(face[i], 2)
            assert local[i, axis] == pytest.approx(half[axis] if positive else -half[axis], abs=1e-9)


def test_ray_box_intersection_axis_parallel_and_inside():
    rotation = np.eye(3)
    t, face, _ = geo.ray_box_intersection(
        np.array([[-5.0, 0, 0], [-5.0, 3, 0], [0.0, 0, 0]]), np.array([[1.0, 0, 0]] * 3), [0, 0, 0], [2, 2, 2], rotation
    )
    assert t[0] == pytest.approx(4.0) and face[0] == 0  # enters through the -x face
    assert np.isinf(t[1]) and np.isinf(t[2])  # parallel outside the slab; starting inside


def test_boxes_overlap_bev_matches_sampling():
    rng = np.random.default_rng(1)
    for _ in range(300):
        ca, cb = rng.uniform(-3, 3, 2), rng.uniform(-3, 3, 2)
        sa, sb = rng.uniform(0.3, 3, 2), rng.uniform(0.3, 3, 2)
        ya, yb = rng.uniform(-np.pi, np.pi, 2)
        overlap = geo.boxes_overlap_bev(ca, sa, ya, cb, sb, yb)
        u = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 80), np.linspace(-0.5, 0.5, 80)), -1).reshape(-1, 2)
        points_a = ca + (u * sa[::-1]) @ geo.yaw_to_matrix(ya)[:2, :2].T
        inside_b = geo.points_in_box(np.c_[points_a, np.zeros(len(u))], [*cb, 0], [*sb, 1], geo.yaw_to_matrix(yb))
        if inside_b.any():
            assert overlap
        elif overlap:  # sampling found no common point: at most a sliver may overlap
            assert not geo.boxes_overlap_bev(ca, sa * 0.97, ya, cb, sb * 0.97, yb)
    shape = geo.boxes_overlap_bev(np.zeros((4, 1, 2)), np.ones((1, 5, 2)), np.zeros(5), np.zeros(2), np.ones(2), 0.0)
    assert shape.shape == (4, 5) and shape.all()


# --------------------------------------------------------------------------- torch (batched)
def test_torch_transforms_match_numpy():
    import torch

    rng = np.random.default_rng(0)
    transforms = np.stack([geo.make_transform(q, t) for q, t in zip(rng.normal(size=(3, 4)), rng.normal(size=(3, 3)))])
    points = rng.normal(size=(3, 5, 3)) * 10
    expected = np.stack([geo.transform_points(t, p) for t, p in zip(transforms, points)])
    got = geo.torch_transform_points(torch.from_numpy(transforms), torch.from_numpy(points))
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-9)
    inverse = geo.torch_invert_transform(torch.from_numpy(transforms)).numpy()
    np.testing.assert_allclose(inverse, geo.invert_transform(transforms), atol=1e-12)


def test_torch_unproject_inverts_projection_and_voxel_coordinates_floor_to_index():
    import torch

    intrinsic = np.array([[800.0, 0.0, 640.0], [0.0, 780.0, 360.0], [0.0, 0.0, 1.0]])
    points = np.array([[1.0, -2.0, 10.0], [-3.0, 0.5, 4.0], [0.0, 0.0, 50.0]])
    pixels, depth = geo.project_to_image(points, intrinsic)
    back = geo.torch_unproject(torch.from_numpy(pixels), torch.from_numpy(depth), torch.from_numpy(intrinsic))
    np.testing.assert_allclose(back.numpy(), points, atol=1e-9)
    grid = geo.VoxelGrid()
    world = np.array([[-51.2, -51.2, -5.0], [0.05, -0.01, 2.99], [51.19, 10.3, 0.0]])
    coords = geo.torch_voxel_coordinates(grid, torch.from_numpy(world))
    np.testing.assert_array_equal(torch.floor(coords).long().numpy(), grid.point_to_index(world))


def test_voxels_in_boxes_equals_voxels_in_box_per_box():
    from cam4docc import geometry as g

    grid = g.VoxelGrid((-6.0, -6.0, -2.0), (6.0, 6.0, 2.0), 0.2)
    rng = np.random.default_rng(7)
    count = 30
    centres = np.column_stack([rng.uniform(-7, 7, count), rng.uniform(-7, 7, count), rng.uniform(-2.5, 2.5, count)])
    sizes = rng.uniform(0.1, 5.0, (count, 3))
    rotations = np.stack([g.quaternion_to_matrix(q) for q in rng.normal(size=(count, 4))])
    rotations[:10] = g.yaw_to_matrix(rng.uniform(-3, 3, 10))  # upright: horizontal box axes
    rotations[10] = np.eye(3)
    for mode in ("oriented", "hull"):
        flat, box = grid.voxels_in_boxes(centres, sizes, rotations, mode)
        for k in range(count):
            np.testing.assert_array_equal(flat[box == k], grid.voxels_in_box(centres[k], sizes[k], rotations[k], mode))
    flat, box = grid.voxels_in_boxes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    assert flat.shape == box.shape == (0,)


def test_voxels_in_upright_box_matches_voxels_in_box():
    rng = np.random.default_rng(2)
    grid = geo.VoxelGrid((-6.0, -6.0, -2.0), (6.0, 6.0, 2.0), 0.2)
    for _ in range(40):
        centre = rng.uniform(-6, 6, 3)
        size = rng.uniform(0.1, 5, 3)
        yaw = rng.uniform(-np.pi, np.pi)
        fast = geo.voxels_in_upright_box(grid, centre, size, yaw)
        np.testing.assert_array_equal(fast, grid.voxels_in_box(centre, size, geo.yaw_to_matrix(yaw)))
        hollow = geo.voxels_in_upright_box(grid, centre, size, yaw, shell=0.4)
        core = grid.voxels_in_box(centre, size - 0.8 - 1e-9, geo.yaw_to_matrix(yaw)) if np.all(size > 0.8) else []
        np.testing.assert_array_equal(hollow, np.setdiff1d(fast, core))


def test_matrices_to_quaternions_matches_matrix_to_quaternion():
    from cam4docc import geometry as g

    rng = np.random.default_rng(3)
    rotations = np.stack(
        [g.quaternion_to_matrix(q) for q in rng.normal(size=(20, 4))] + [np.eye(3), g.yaw_to_matrix(np.pi)]
    )
    batched = g.matrices_to_quaternions(rotations)
    for rotation, q in zip(rotations, batched):
        expected = g.matrix_to_quaternion(rotation)
        assert np.allclose(q, expected, atol=1e-9) or np.allclose(q, -expected, atol=1e-9) and abs(q[0]) < 1e-9
    assert g.matrices_to_quaternions(np.zeros((0, 3, 3))).shape == (0, 4)


def test_range_image_pixels_invert_directions_and_follow_the_layout():
    import torch

    shape, fov = (8, 32), (-25.0, 15.0)
    directions = geo.torch_range_image_directions(shape, fov)
    ranges = torch.rand(shape) * 50 + 1
    row, column, distance, inside = geo.torch_range_image_pixels(directions * ranges[..., None], shape, fov)
    rows, columns = torch.meshgrid(torch.arange(shape[0]), torch.arange(shape[1]), indexing="ij")
    assert bool(inside.all())
    np.testing.assert_array_equal(row.numpy(), rows.numpy())
    np.testing.assert_array_equal(column.numpy(), columns.numpy())
    np.testing.assert_allclose(distance.numpy(), ranges.numpy(), rtol=1e-5)
    # x forward lands mid-image; straight up / down and the origin are outside the field of view
    points = torch.tensor([[10.0, 0.0, 0.0], [0.0, 0.0, 5.0], [0.0, 0.0, -5.0], [0.0, 0.0, 0.0]])
    row, column, _, inside = geo.torch_range_image_pixels(points, shape, fov)
    assert int(column[0]) == shape[1] // 2 and inside.tolist() == [True, False, False, False]
