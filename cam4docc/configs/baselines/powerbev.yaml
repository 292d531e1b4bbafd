# PowerBEV (Li et al., IJCAI 2023; github EdwardLeeLPZ/PowerBEV), its long setting (powerbev.yml):
# EfficientNet-B4 on 6 cameras at 224 x 480 (900 x 1600 resized by 0.3, 46 top rows cropped: our
# loader's deterministic resize / crop), Lift-Splat depth bins [2, 50) m at 1 m, a 200 x 200 BEV grid
# of 0.5 m over +-50 m in the ego frame (height in one 20 m cell), 3 past frames -> t = -1..4,
# two spatio-temporal branches (segmentation, backward centripetal flow). cam4docc.models.baselines.powerbev_net;
# docs/baselines.md. PowerBEV-3D is its forecast lifted into the 512 x 512 x 40 grid
# (cam4docc.models.baselines.powerbev_lifting). Its published weights convert with
#   cam4docc convert-checkpoint --from powerbev PowerBEV_long.ckpt --out powerbev.ckpt
# Training as PowerBEV's: Adam-like (our AdamW at PowerBEV's weight decay 1e-7), lr 3e-4 constant,
# gradient norm clipped at 5, 20 epochs, batch 2 per GPU on 4 GPUs, 16-bit mixed precision.
base: ../ocfnet/paper.yaml
task: 1
model:
  name: powerbev
  image_size: [224, 480]
  feature_stride: 8
  depth_bins: [2.0, 50.0, 1.0]
  context_channels: 64
  # EfficientNet-B4's ImageNet weights from torchvision (the efficientnet-pytorch weights PowerBEV
  # starts from, ported; downloaded into the torch cache on first use); pretrained_path=FILE for a local copy
  pretrained: imagenet
  checkpointing: false
  loss:
    depth_weight: 0.0   # PowerBEV has no depth supervision
  powerbev:
    trunk: efficientnet_b4
    x_bound: [-50.0, 50.0, 0.5]
    y_bound: [-50.0, 50.0, 0.5]
    z_bound: [-10.0, 10.0, 20.0]
    features: [16, 24, 32, 48, 64]
    blocks: 3
    latent: 16
    bn_momentum: 0.05
    class_weights: [1.0, 2.0]
    top_k_ratio: 0.25
    future_discount: 0.95
    lidar_in_ego: [0.943713, 0.0, 1.84023, -90.0]
    lift_voxel: 0.2
    lift_heights: [-1, 9]
data:
  batch_size: 2
  augment: false
optim:
  lr: 3.0e-4
  weight_decay: 1.0e-7
  backbone_lr_multiplier: 1.0
  warmup_steps: 0
  min_lr_ratio: 1.0
  grad_clip: 5.0
trainer:
  max_epochs: 20
  precision: "16-mixed"
