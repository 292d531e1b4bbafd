"""Shared fixtures: small synthetic worlds in the nuScenes format (generated once per session)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def mini_world(tmp_path_factory):
    """``SynthInfo`` of a small world: 2 scenes (1 train, 1 val) x 8 key frames, 90 x 160
    images, all eight GMO categories, some tracks with a missing middle annotation."""
    from cam4docc.synthetic import generate

    return generate(tmp_path_factory.mktemp("mini_world"), "mini", seed=0, num_scenes=2, frames_per_scene=8,
                    image_size=(90, 160), progress=False)


@pytest.fixture(scope="session")
def constant_velocity_world(tmp_path_factory):
    """``SynthInfo`` of one scene (listed in train and val) x 8 key frames on a straight road:
    the ego and every agent move at constant velocity, and every agent stays within 45 m of
    the ego in x and y at every key frame; key frames exactly 0.5 s apart."""
    from cam4docc.synthetic import generate

    return generate(tmp_path_factory.mktemp("constant_velocity_world"), "mini", seed=1, num_scenes=1,
                    frames_per_scene=8, image_size=(90, 160), constant_velocity=True, keep_in_range=True,
                    progress=False)
