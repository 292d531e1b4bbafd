# The reference's network, module for module (github haomo-ai/Cam4DOcc,
# projects/configs/baselines/OCFNet_in_Cam4DOcc_V1.1.py, commit 542f14a): 2 classes (inflated GMO
# vs the rest), checked against its own code run side by side (tests/test_reference_model.py).
# Where it departs from the paper it does what the reference does (cam4docc/models/README.md,
# "Reference presets"): six outputs t = -1..4, the nearest-voxel warp with its unwarped last chunk,
# the reference's pose channels, the pooled loss with GSO-and-GMO weight 5, no depth loss.
# Training as the reference's config: the paper preset's optimiser and schedule, 24 epochs.
base: paper.yaml
model:
  name: ocfnet
  image_size: [896, 1600]
  num_past: 2
  num_future: 4
  num_classes: 2
  voxel_factor: 4
  depth_bins: [2.0, 58.0, 0.5]
  feature_stride: 16
  image_encoder: resnet50_secondfpn   # torchvision ResNet-50 (mmdet's names), SECOND's FPN 4 x 128
  fpn_channels: 128
  frozen_stem: true                   # mmdet ResNet frozen_stages=0
  lifting: splat_reference            # linspace pixels, bin-start depths, truncated voxel indices
  depth_net: bevdepth_reference       # BEVDepth DepthNet: camera SE gates, 3 blocks, ASPP, DCN (4 groups)
  depth_net_channels: 512
  context_channels: 64
  warp: nearest
  warp_last_chunk: false
  warp_chunk_gradient: true          # its backward: past voxels' gradient x chunk size (~ voxels / 32)
  pose_encoding: reference
  voxel_encoder: resnet18_3d          # CustomResNet3D: a 1 x 1 x 1 stem, 2 basic blocks per stage
  voxel_stem_kernel: 1
  voxel_channels_per_frame: [32, 64, 128, 256]
  voxel_encoder_strides: [1, 2, 2, 2]
  predictor: residual_3d              # Predictor: Residual (3, 3, 1) x 2 / 1 / 2, time 3 -> 6
  predictor_blocks: [2, 1, 2]
  predictor_kernel: [3, 3, 1]
  decoder: fpn_3d_reference           # FPN3D: every scale kept, 6 x 32 channels each
  decoder_channels_per_frame: 32
  head: multiscale                    # OccHead / FlowHead: soft-weighted fusion of the 4 scales
  num_past_outputs: 1                 # n_future_frames_plus = 6: t = -1..4
  separate_flow_stream: true
  norm_3d: batch                      # SyncBN
  checkpointing: false                # with_cp=False (BatchNorm statistics as the reference's; true fits 40 GB)
  loss:
    occupancy_weight: 0.5
    flow_weight: 0.05                 # 0.5 x 0.1 in its FlowHead
    depth_weight: 0.0                 # disable_loss_depth=True
    class_weights: [1.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0]   # free 1, every other class 5
    reduction: pooled
trainer:
  max_epochs: 24
