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
