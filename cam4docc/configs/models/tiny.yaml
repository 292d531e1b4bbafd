# A tiny OCFNet that trains on CPU in minutes on the small synthetic world: the paper's
# architecture (every part, two streams) at small sizes: 64 x 112 images, a MobileNetV3-small + FPN,
# 28 depth bins of 2 m, 64 x 64 x 5 voxel features at 1.6 m, few channels.
base: paper.yaml
model:
  image_size: [64, 112]
  voxel_factor: 8
  depth_bins: [2.0, 58.0, 2.0]
  feature_stride: 8
  image_encoder: mobilenet_v3_small_fpn
  fpn_channels: 16
  depth_net_channels: 32
  depth_net_blocks: 1
  context_channels: 8
  voxel_channels_per_frame: [2, 4, 8, 16]
  decoder_channels_per_frame: 8  # 4 never learned to leave "all free" (cam4docc/models/README.md)
  occupancy_prior: [0.95, 0.03, 0.02]  # start from "mostly free": short CPU runs learn the scene sooner
  # one sample per batch: BatchNorm's running averages describe no single volume
  # (docs/training.md, "Normalisation at small batches")
  norm_3d: instance
