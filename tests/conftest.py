"""Shared fixtures: small synthetic worlds in the nuScenes format (generated once per session),
and the benchmark scripts as modules."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

# Hypothesis's too_slow health check is a wall-clock threshold: on a loaded 2-core machine (AMD
# EPYC, 5 users) test_geometry's index strategy took 1.02 s for its first inputs and failed it.
# The properties themselves do not depend on speed; their @settings keep their own limits.
settings.register_profile("cam4docc", suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("cam4docc")

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def import_benchmark(name: str):
    """``benchmarks/<name>.py`` as the module ``name``, with its folder on ``sys.path`` as when it
    runs as a script (it imports its neighbours)."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = sys.modules[name] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def load_benchmark():
    """``import_benchmark``, for the tests of a benchmark script."""
    return import_benchmark


@pytest.fixture(scope="session")
def mini_world(tmp_path_factory):
    """``SynthInfo`` of a small world: 2 scenes (1 train, 1 val) x 8 key frames, 90 x 160
    images, all eight GMO categories, some tracks with a missing middle annotation."""
    from cam4docc.synthetic import generate

    return generate(tmp_path_factory.mktemp("mini_world"), "mini", seed=0, num_scenes=2, frames_per_scene=8,
                    image_size=(90, 160), progress=False)


@pytest.fixture(scope="session")
def small_built_world(mini_world, tmp_path_factory):
    """``mini_world`` built on a 25.6 m label grid (128 x 128 x 40 voxels of 0.2 m, z -5..3 m: 16 x
    16 x 5 tiny-model voxels), for fast end-to-end training, prediction and evaluation."""
    from cam4docc.builder.config import BuildConfig
    from cam4docc.builder.runner import run_build
    from cam4docc.config import GridConfig
    from cam4docc.sources.nuscenes import NuScenesSource

    out = tmp_path_factory.mktemp("small_built_world")
    grid = GridConfig((-12.8, -12.8, -5.0), (12.8, 12.8, 3.0), 0.2)
    run_build(NuScenesSource(mini_world.dataroot, mini_world.version, mini_world.occupancy_root), out,
              BuildConfig(grid=grid), workers=1, progress=False)
    return out


@pytest.fixture(scope="session")
def constant_velocity_world(tmp_path_factory):
    """``SynthInfo`` of one scene (listed in train and val) x 8 key frames on a straight road:
    the ego and every agent move at constant velocity, and every agent stays within 45 m of
    the ego in x and y at every key frame; key frames exactly 0.5 s apart."""
    from cam4docc.synthetic import generate

    return generate(tmp_path_factory.mktemp("constant_velocity_world"), "mini", seed=1, num_scenes=1,
                    frames_per_scene=8, image_size=(90, 160), constant_velocity=True, keep_in_range=True,
                    progress=False)
