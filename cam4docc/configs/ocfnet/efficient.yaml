# The efficient OCFNet (configs/models/efficient.yaml: at most a third of the paper model's
# FLOPs) trained with the paper's recipe (the same sections as paper.yaml).
base: ../models/efficient.yaml
task: 1
model:
  # the ResNet-18 trunk starts from torchvision's ImageNet weights, as the paper's ResNet-50 does (downloaded into
  # the torch cache on first use; model.pretrained_path=FILE reads a local copy instead)
  pretrained: imagenet
data:
  batch_size: 1
  workers: 6
  augment: true
  resize_jitter: [-0.06, 0.11]
  subset_fraction: 1.0
  subset_mode: uniform
optim:
  lr: 3.0e-4
  weight_decay: 0.01
  backbone_lr_multiplier: 0.1
  warmup_steps: 500
  grad_clip: 35.0
trainer:
  max_epochs: 15
  precision: bf16-mixed
  accelerator: gpu
  devices: 8
  num_nodes: 1
  strategy: ddp
  sync_batchnorm: true   # the reference's SyncBN: statistics over the batch of 8, not 1 per GPU
  logger: csv
  log_every_n_steps: 50
