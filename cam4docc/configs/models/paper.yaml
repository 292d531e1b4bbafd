# OCFNet as the paper (and its public reference configuration) describes it:
# 896 x 1600 inputs from six cameras, three frames (t = -2..0), five outputs (t = 0..4),
# ResNet-50 + FPN (4 x 128 = 512 channels at stride 16), LSS with a BEVDepth-style depth net
# (112 bins of 0.5 m over [2, 58) m, 64 context channels), 128 x 128 x 10 voxel features at 0.8 m,
# (64 + 6) x 3 = 210 input channels, 3D ResNet-18 with (Np + 1) x (32, 64, 128, 256) channels and
# strides (1, 2, 2, 2), residual 3D blocks 2 / 1 / 2 (kernel 3 x 3 x 1), 3D FPN to (Nf + 1) x 32,
# one stream each for occupancy and flow. Loss weights 0.5 / 0.05 / 0.5 (Eq. 4).
model:
  name: ocfnet
  image_size: [896, 1600]
  cameras: [CAM_FRONT_LEFT, CAM_FRONT, CAM_FRONT_RIGHT, CAM_BACK_LEFT, CAM_BACK, CAM_BACK_RIGHT]
  num_past: 2
  num_future: 4
  num_classes: 2
  voxel_factor: 4
  depth_bins: [2.0, 58.0, 0.5]
  feature_stride: 16
  image_encoder: resnet50_fpn
  fpn_channels: 128
  pretrained_path: null   # e.g. a local torchvision resnet50-11ad3fa6.pth; never downloaded
  # The architecture presets start from random weights (profiling, tests); the training presets
  # ocfnet/paper and ocfnet/efficient set `pretrained: imagenet` (the paper's ImageNet start).
  pretrained: null
  depth_net: bevdepth
  depth_net_channels: 512
  depth_net_blocks: 3
  context_channels: 64
  warp_past: true
  pose_channels: true
  voxel_encoder: resnet18_3d
  voxel_channels_per_frame: [32, 64, 128, 256]
  voxel_encoder_strides: [1, 2, 2, 2]
  predictor: residual_3d
  predictor_blocks: [2, 1, 2]
  predictor_kernel: [3, 3, 1]
  decoder: fpn_3d
  decoder_channels_per_frame: 32
  separate_flow_stream: true
  loss:
    occupancy_weight: 0.5
    flow_weight: 0.05
    depth_weight: 0.5
    class_weights: [1.0, 5.0, 1.0]
    ignore_index: 255
    flow_beta: 1.0
    depth_loss: bce
