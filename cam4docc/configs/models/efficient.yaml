# An efficient OCFNet: the paper's input (896 x 1600, six cameras, three frames) and voxel grid
# (128 x 128 x 10), at well under a third of the paper preset's FLOPs (`cam4docc profile
# --config efficient` counts them). Savings, largest first: a ResNet-18 trunk instead of
# ResNet-50 (FPN at 4 x 64 channels); one voxel encoder / predictor / decoder stream shared by
# the occupancy and flow heads (PowerBEV shares its decoder the same way); half the voxel
# channels; a lighter depth net (128 channels, one residual block).
base: paper.yaml
model:
  image_encoder: resnet18_fpn
  fpn_channels: 64
  depth_net_channels: 128
  depth_net_blocks: 1
  voxel_channels_per_frame: [16, 32, 64, 128]
  decoder_channels_per_frame: 16
  separate_flow_stream: false
