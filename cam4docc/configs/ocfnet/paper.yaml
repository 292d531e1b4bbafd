# OCFNet training as the paper describes it (Sec. 5.1, supplementary B): AdamW, lr 3e-4,
# weight decay 0.01, 15 epochs, batch 8 on 8 GPUs (1 per GPU), task 1 (inflated GMO).
# The paper's OCFNet-dagger trains on all sequences (this preset); its OCFNet on a uniform
# 1/6 of them: add data.subset_fraction=0.1667.
# From the public reference configuration: backbone lr x 0.1, gradient clipping at norm 35,
# cosine schedule with a 500-step warm-up, resize jitter (-0.06, 0.11).
base: ../models/paper.yaml
task: 1
model:
  # the trunk starts from torchvision's ImageNet ResNet-50 weights, as the paper's does (downloaded into
  # the torch cache on first use; model.pretrained_path=FILE reads a local copy instead)
  pretrained: imagenet
  # the residual blocks recomputed in the backward: one step's peak 37 -> 23 GiB in bf16, so a
  # 40 GB GPU trains it (docs/training.md, "Training memory"), for x1.25 the step's compute (measured on CPU)
  checkpointing: true
data:
  batch_size: 1          # per GPU: 8 GPUs give the paper's batch of 8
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
