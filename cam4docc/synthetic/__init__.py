"""A procedurally generated world written in the exact nuScenes v1.0 format.

``generate(out_dir, preset="mini", seed=0, num_scenes=None, overwrite=False, **options)``
writes, under ``out_dir`` (the dataroot):

- ``<version>/*.json``: the 13 nuScenes tables (``NuScenes(version, dataroot)`` loads them);
  version ``v1.0-mini`` for the mini preset, ``v1.0-trainval`` for full;
- ``<version>/splits.json``: ``{"train": [scene names], "val": [scene names]}`` (the builder
  reads this instead of nuScenes' hard-coded split lists);
- ``samples/CAM_*/*.jpg`` (six cameras) and ``samples/LIDAR_TOP/*.pcd.bin`` (float32 x, y, z,
  intensity, ring), one per key frame (2 Hz), each sensor with its own timestamp and ego pose;
- ``nuScenes-Occupancy/scene_<scene_token>/occupancy/<lidar_token>.npy``: int32 rows
  [z, y, x, class] (OpenOccupancy ids) over 512 x 512 x 40 voxels of 0.2 m in that key frame's
  LIDAR_TOP frame;
- ``maps/<token>.png``, ``README`` (says the data are synthetic), ``synth_config.json`` (the
  resolved settings) and ``synth_result.json`` (counts and timings).

The world behind the files is analytic (``SynthInfo.worlds()`` rebuilds it): a flat ground with
roads, sidewalks and terrain, buildings, poles, trees, barriers and cones as boxes, and agents of
all eight GMO categories moving with realistic sizes and speeds. Visibility tokens come from the
rendered cameras, ``num_lidar_pts`` from the rendered LiDAR. Options (``WorldOptions``) include
``frames_per_scene``, ``image_size``, ``constant_velocity`` (straight road, constant speeds),
``keep_in_range``, ``gap_fraction``, ``annotate_unseen`` and ``key_frame_interval``.

Hand-made scenes for tests: ``custom_world(name, index, options, ego_speed, statics, agents)``
builds a straight-road world with exactly the given boxes; ``write_worlds(out_dir, worlds)``
writes such worlds as one nuScenes dataset. ``cam4docc.synthetic.lyft`` rewrites a world in the
Lyft Level 5 layout (``cam4docc synth --format lyft``).
"""

from cam4docc.synthetic.generate import PRESETS, SynthInfo, generate, split_scenes, write_worlds
from cam4docc.synthetic.layout import custom_world
from cam4docc.synthetic.world import WorldOptions

__all__ = ["PRESETS", "SynthInfo", "WorldOptions", "custom_world", "generate", "split_scenes", "write_worlds"]
