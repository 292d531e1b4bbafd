"""The builder end to end on the synthetic worlds (nuScenes format + nuScenes-Occupancy)."""

import json

import numpy as np
import pytest

from cam4docc import io
from cam4docc.builder.config import BuildConfig
from cam4docc.builder.runner import run_build
from cam4docc.sources.nuscenes import NuScenesSource
from cam4docc.tasks import TASKS


@pytest.fixture(scope="module")
def built_mini(mini_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("built_mini")
    source = NuScenesSource(mini_world.dataroot, mini_world.version, mini_world.occupancy_root)
    return out, run_build(source, out, BuildConfig(), workers=2, progress=False)


def test_mini_world_builds_and_reads_back(mini_world, built_mini):
    out, summary = built_mini
    frames = mini_world.options.frames_per_scene
    per_scene = frames - 6
    assert summary["sequences_written"] == 2 * per_scene and not summary["skipped"]
    assert io.list_sequences(out, "train") == [
        f"{mini_world.splits['train'][0]}_{p:04d}" for p in range(2, 2 + per_scene)
    ]
    assert json.loads((out / "build_summary.json").read_text())["instances"] == summary["instances"] > 0
    for n, sequence_id in enumerate(io.list_sequences(out)):
        meta = io.read_meta(out, sequence_id)
        labels = io.SequenceLabels(out, sequence_id)
        ids = {i.id for i in meta.instances}
        assert ids == set(range(1, len(ids) + 1))
        assert set(np.unique(labels.gmo.values["instance"])) <= ids
        assert set(np.unique(labels.fine.values["instance"])) - {0} <= ids
        for frame in meta.frames:
            assert len(frame.cameras) == 6
            assert all((mini_world.dataroot / camera.path).is_file() for camera in frame.cameras)
        if n:
            continue  # dense checks on one sequence: 4 tasks x 5 x 10.5 M voxels each
        dense = {task: io.read_labels(out, sequence_id, task) for task in TASKS}
        assert all(d.shape == (5, 512, 512, 40) for d in dense.values())
        assert (dense[1] == io.GMO).sum() == len(labels.gmo.index) > 0
        assert (dense[4] == io.GSO).sum() > 0 and (dense[3] == io.GSO).sum() > 0
        for t, (index, flow) in enumerate(io.read_flow(out, sequence_id)):
            assert np.all(np.isfinite(flow)) and len(index) == (dense[1][t] == io.GMO).sum()
            assert np.abs(flow).max() < 40.0  # metres: one 0.5 s step of a large object, not garbage


def test_constant_velocity_world_has_constant_velocity_centres(constant_velocity_world, tmp_path):
    info = constant_velocity_world
    source = NuScenesSource(info.dataroot, info.version, info.occupancy_root)
    summary = run_build(source, tmp_path, BuildConfig(), progress=False)
    assert summary["sequences_written"] >= 1
    for sequence_id in io.list_sequences(tmp_path, "train"):
        labels = io.SequenceLabels(tmp_path, sequence_id)
        steps = np.diff(labels.centres[:, 1:], axis=0)  # (T - 1) x K x 3, NaN where absent
        for k in range(steps.shape[1]):
            present = np.all(np.isfinite(steps[:, k]), axis=1)
            if present.sum() >= 2:
                # constant velocity in the global frame and a constant-velocity, straight ego:
                # the same displacement every 0.5 s in the present frame too
                np.testing.assert_allclose(steps[present, k], steps[present, k][:1].repeat(present.sum(), 0), atol=0.02)
        assert summary["dropped_instances"].get("left_range", 0) == 0  # every agent stays in range
