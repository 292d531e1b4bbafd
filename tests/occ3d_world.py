"""A small synthetic world with its Occ3D-nuScenes tree, for the tests of the Occ3D protocol."""

from __future__ import annotations

from pathlib import Path

#: 1 scene (in train and val) x 13 key frames: two sliding windows of 5 + 6 frames (one by OccWorld's count).
SCENES, FRAMES = 1, 13


def make_occ3d_world(folder: Path, seed: int = 0, frames: int = FRAMES, **options):
    """``SynthInfo`` of a small world whose ``gts/`` tree is written."""
    from cam4docc.synthetic import generate
    from cam4docc.synthetic.occ3d_format import write_occ3d_tree

    info = generate(folder, "mini", seed=seed, num_scenes=SCENES, frames_per_scene=frames, image_size=(90, 160),
                    progress=False, **options)
    write_occ3d_tree(info.dataroot, info.version)
    return info


def build_occ3d_root(world_folder: Path, built_folder: Path, frames: int = FRAMES):
    """``Occ3DRoot`` of ``make_occ3d_world(world_folder, frames=frames)`` built into
    ``built_folder`` with every sliding window (``windows=all``)."""
    from cam4docc.builder.occ3d_build import Occ3DBuildConfig, run_occ3d_build
    from cam4docc.io.occ3d_root import Occ3DRoot
    from cam4docc.sources.occ3d import open_occ3d

    world = make_occ3d_world(world_folder, frames=frames)
    run_occ3d_build(open_occ3d(world.dataroot, world.version), built_folder, Occ3DBuildConfig(windows="all"),
                    progress=False)
    return Occ3DRoot(built_folder)
