# PowerBEV at CPU size for the synthetic world (smoke tests, the demo): every module of the
# `powerbev` preset, with an EfficientNet-B0 trunk (PowerBEV's other choice), 64 x 112 images,
# depth bins of 4 m, a 64 x 64 BEV grid of 1.6 m over +-51.2 m, few channels.
# Bound it with trainer.max_minutes=N.
base: powerbev.yaml
model:
  image_size: [64, 112]
  depth_bins: [2.0, 50.0, 4.0]
  context_channels: 8
  pretrained: null
  voxel_factor: 8
  powerbev:
    trunk: efficientnet_b0
    x_bound: [-51.2, 51.2, 1.6]
    y_bound: [-51.2, 51.2, 1.6]
    features: [4, 4, 8, 8, 8]
    latent: 8
data:
  batch_size: 1
  workers: 2
optim:
  lr: 1.0e-3
trainer:
  max_epochs: 30
  precision: "32"
  accelerator: auto   # the CPU here, a GPU where there is one (not the long setting's 4 GPUs)
  devices: 1
  strategy: auto
  sync_batchnorm: false
  logger: csv
  log_every_n_steps: 5
