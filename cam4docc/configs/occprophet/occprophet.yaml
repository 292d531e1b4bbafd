# OccProphet (ICLR 2025; github JLChen-C/OccProphet, projects/configs/occprophet/
# OccProphet_4x1_inf-GMO_nuscenes.py), module for module, checked against its own code run side by
# side (tests/test_occprophet_reference.py). nuScenes task 1 (inflated GMO); the other tasks and
# Lyft: occprophet-task2 / -task3 / -task4, occprophet_lyft. Its image side and voxel grid are the
# reference OCFNet's (ocfnet-v1.1: the depth net, frustum, pose channels, heads, loss) at half the
# input size with a ResNet-34 trunk; its predictor is its own (cam4docc/models/README.md, "OccProphet").
# Training as its config: 4 GPUs x 1 sample, AdamW 3e-4 (trunk x 0.1), clip 35, 24 epochs, float32.
base: ../ocfnet/ocfnet-v1.1.yaml
task: 1
model:
  name: occprophet
  image_size: [448, 800]
  image_encoder: resnet34_dcn_gc_secondfpn   # DCN + context blocks in stages 2-4, SECOND's FPN 4 x 128
  pretrained: imagenet                      # its torchvision://resnet34 start
  warp: occprophet                          # its warp writes 4 voxels per past volume (see the README)
  occprophet:
    embed_channels: 32          # trans_embed_dims
    channels_per_head: 32
    window_size: 7
    levels: 3
    observer_kernel: 3          # pre_unet in_proj_kernel_size
    height_kernel: 3
    fusion_residual: false
    generator_kernel: 1
    unused_generator_attention: true   # leave_attn_unused: its checkpoints hold those weights
data:
  resize_jitter: [-0.06, 0.11]
trainer:
  max_epochs: 24
  devices: 4
  precision: "32"
