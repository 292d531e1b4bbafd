# A tiny OCFNet run that trains on CPU in minutes (the synthetic world, smoke tests, the demo).
# Bound it by wall-clock time with trainer.max_minutes=N.
base: ../models/tiny.yaml
task: 1
data:
  batch_size: 1
  workers: 2
  augment: true
optim:
  lr: 1.0e-3
  warmup_steps: 20
trainer:
  max_epochs: 30
  precision: "32"
  accelerator: auto
  devices: 1
  logger: csv
  log_every_n_steps: 5
  precise_bn_batches: 4   # small data, batch 1: recompute BatchNorm statistics each epoch
