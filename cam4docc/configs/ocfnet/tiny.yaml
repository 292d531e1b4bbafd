# A tiny OCFNet run that trains on CPU in minutes (the synthetic world, smoke tests, the demo).
# Bound it by wall-clock time with trainer.max_minutes=N.
base: ../models/tiny.yaml
task: 1
data:
  batch_size: 1
  workers: 2
  augment: true
optim:
  # short CPU runs (tens to hundreds of steps): 5e-3 learns GMO and GSO within ~100 steps where
  # 1e-3 had not left "all free" (demo world, task 3: GMO IoU_f 0.0 -> 10.9 after 3 min)
  lr: 5.0e-3
  warmup_steps: 20
trainer:
  max_epochs: 30
  precision: "32"
  accelerator: auto
  devices: 1
  logger: csv
  log_every_n_steps: 5
  precise_bn_batches: 4   # small data, batch 1: recompute BatchNorm statistics each epoch
