"""Occ3D-nuScenes as a label source, and the synthetic world's Occ3D tree."""

from __future__ import annotations

import numpy as np
import pytest
from occ3d_world import FRAMES, make_occ3d_world

from cam4docc import occ3d
from cam4docc.io.occ3d import (
    FrameBoxes,
    Occ3DFormatError,
    Occ3DLabels,
    move_to_frame,
    read_forecast,
    read_frame,
    read_labels,
    write_forecast,
    write_frame,
    write_labels,
)
from cam4docc.sources.base import SourceError
from cam4docc.sources.occ3d import open_occ3d
from cam4docc.synthetic.occ3d_format import observed_voxels


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_occ3d_world(tmp_path_factory.mktemp("occ3d_source"))


def test_tree_has_every_key_frame_in_occ3d_format(world):
    source = open_occ3d(world.dataroot, world.version)
    (info,) = source.scenes()
    scene = source.scene(info.token)
    assert len(scene.frames) == FRAMES
    source.check_scene(scene)
    labels = source.read_labels(scene, scene.frames[0])
    assert labels.semantics.shape == occ3d.SHAPE == (200, 200, 16)
    counts = np.bincount(labels.semantics.ravel(), minlength=occ3d.NUM_LABELS)
    # the ground (driveable surface) and some vehicles; most voxels free
    assert counts[11] > 1000 and counts[occ3d.FREE] > 0.8 * occ3d.GRID.num_voxels
    assert counts[[2, 3, 4, 5, 6, 7, 9, 10]].sum() > 0
    # the ground sits in the layer holding z = 0 of the ego frame: index 2 of [-1, 5.4) at 0.4 m
    ground = np.argwhere(labels.semantics == 11)
    assert np.bincount(ground[:, 2]).argmax() == 2
    # the cameras see the road ahead, not the voxel under their own mount; not every occupied voxel
    assert labels.mask_camera[120:140, 98:102, 3].any() and not labels.mask_camera[100, 100, 3]
    occupied = labels.semantics != occ3d.FREE
    assert 0 < (labels.mask_camera & occupied).sum() < occupied.sum()


def test_observed_voxels_stop_at_the_first_occupied_voxel():
    occupied = np.zeros(occ3d.SHAPE, bool)
    occupied[150, 100, 5] = True  # 20 m ahead at z 1.0..1.4
    origin = np.array([[0.0, 0.0, 1.2]])
    seen = observed_voxels(occupied, origin, np.array([[1.0, 0.0, 0.0]]))
    assert seen[100:151, 100, 5].all() and not seen[151:, 100, 5].any()
    seen_back = observed_voxels(occupied, origin, np.array([[-1.0, 0.0, 0.0]]))
    assert seen_back[:100, 100, 5].all() and seen_back.sum() == 100  # (x = 0 is the lower face of voxel 100)


def test_missing_and_malformed_frames_name_the_file(world, tmp_path):
    source = open_occ3d(world.dataroot, world.version)
    scene = source.scene(source.scenes()[0].token)
    path = source.labels_path(scene.name, scene.frames[3].sample_token)
    moved = path.with_name("moved.npz")
    path.rename(moved)
    try:
        with pytest.raises(Occ3DFormatError, match=str(path)):
            source.check_scene(scene)
        with pytest.raises(Occ3DFormatError, match="labels file not found"):
            source.read_labels(scene, scene.frames[3])
    finally:
        moved.rename(path)
    bad = tmp_path / "labels.npz"
    np.savez_compressed(bad, semantics=np.zeros((200, 200, 8), np.uint8), mask_lidar=np.zeros(occ3d.SHAPE, np.uint8),
                        mask_camera=np.zeros(occ3d.SHAPE, np.uint8))
    with pytest.raises(Occ3DFormatError, match=rf"{bad}: semantics has shape \(200, 200, 8\)"):
        read_labels(bad)
    np.savez_compressed(bad, semantics=np.full(occ3d.SHAPE, 18, np.uint8), mask_lidar=np.zeros(occ3d.SHAPE, np.uint8),
                        mask_camera=np.zeros(occ3d.SHAPE, np.uint8))
    with pytest.raises(Occ3DFormatError, match="outside the labels"):
        read_labels(bad)
    np.savez_compressed(bad, semantics=np.zeros(occ3d.SHAPE, np.uint8))
    with pytest.raises(Occ3DFormatError, match="no mask_lidar, mask_camera"):
        read_labels(bad)
    bad.write_bytes(b"not a zip")
    with pytest.raises(Occ3DFormatError, match=f"{bad}: cannot read"):
        read_labels(bad)
    with pytest.raises(SourceError, match="no such folder"):
        open_occ3d(world.dataroot, world.version, tmp_path / "nowhere")


def test_labels_frames_and_forecasts_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    semantics = np.where(rng.random(occ3d.SHAPE) < 0.1, rng.integers(0, 17, occ3d.SHAPE), 17).astype(np.uint8)
    labels = Occ3DLabels(semantics, rng.random(occ3d.SHAPE) < 0.5, rng.random(occ3d.SHAPE) < 0.3)
    write_labels(tmp_path / "labels.npz", labels)
    back = read_labels(tmp_path / "labels.npz")
    for name in ("semantics", "mask_lidar", "mask_camera"):
        assert np.array_equal(getattr(back, name), getattr(labels, name))
    write_frame(tmp_path / "frame.npz", labels, FrameBoxes.empty())
    first = (tmp_path / "frame.npz").read_bytes()
    write_frame(tmp_path / "frame.npz", labels, FrameBoxes.empty())
    assert (tmp_path / "frame.npz").read_bytes() == first  # deterministic: a resumed build rewrites the same bytes
    back, boxes = read_frame(tmp_path / "frame.npz", with_boxes=True)
    assert np.array_equal(back.semantics, semantics) and np.array_equal(back.mask_camera, labels.mask_camera)
    assert len(boxes.centres) == 0
    forecast = np.stack([semantics, np.full(occ3d.SHAPE, 17, np.uint8)])
    write_forecast(tmp_path / "f.npz", forecast)
    assert np.array_equal(read_forecast(tmp_path / "f.npz", 2), forecast)
    with pytest.raises(Occ3DFormatError, match="2 forecast steps, the protocol scores 6"):
        read_forecast(tmp_path / "f.npz", 6)


def test_move_to_frame_shifts_by_whole_voxels():
    semantics = np.full(occ3d.SHAPE, 17, np.uint8)
    semantics[120, 80, 3] = 4
    target_from_source = np.eye(4)
    target_from_source[0, 3] = -2.0  # the target ego is 2 m ahead: things appear 5 voxels closer
    moved = move_to_frame(semantics, target_from_source)
    assert moved[115, 80, 3] == 4 and (moved != 17).sum() == 1


def test_move_to_frame_equals_the_geometry_package_chain():
    from cam4docc import geometry as geo

    rng = np.random.default_rng(1)
    semantics = rng.integers(0, 18, occ3d.SHAPE).astype(np.uint8)
    target_from_source = geo.make_transform(geo.yaw_to_matrix(-0.37), [-7.3, 2.1, 0.05])
    grid = occ3d.GRID
    centres = geo.transform_points(geo.invert_transform(target_from_source),
                                   grid.index_to_centre(np.indices(grid.shape).reshape(3, -1).T))
    source = grid.point_to_index(centres)
    inside = grid.in_range(source)
    expected = np.full(grid.num_voxels, occ3d.FREE, np.uint8)
    expected[inside] = semantics.reshape(-1)[grid.flatten(source[inside])]
    assert np.array_equal(move_to_frame(semantics, target_from_source), expected.reshape(grid.shape))
