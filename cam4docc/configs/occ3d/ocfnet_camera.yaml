# The Occ3D protocol's camera track (docs/occ3d.md, "The camera track"): OCFNet forecasting the
# 18 labels from the cameras, as OccWorld-D / PreWorld do. The shared-stream tiny recipe of the
# zoo's OCFNet-dagger (docs/training.md, "The shipped zoo"; without its Lovasz term) on the
# Occ3D grid in the present ego frame: 200 x 200 x 16 voxels of 0.4 m coarsened 4 x to
# 50 x 50 x 4 model voxels of 1.6 m; 5 input key frames (num_past 4 + the present), 6 future.
# Model class 0 is free, Occ3D label c is class c + 1 (cam4docc.data.occ3d_camera). CPU-sized:
# 2.8 M parameters.
base: ../models/tiny.yaml
model:
  image_size: [88, 160]
  feature_stride: 4
  lift_stride: 4
  depth_bins: [2.0, 58.0, 1.0]
  semantic: lift
  voxel_pooling: mean
  separate_flow_stream: false
  num_past: 4
  num_future: 6
  num_classes: 18
  grid:
    lower: [-40.0, -40.0, -1.0]
    upper: [40.0, 40.0, 5.4]
    voxel_size: 0.4
  voxel_factor: 4
  # start from "mostly free" (free, then the 17 labels alike)
  occupancy_prior: [0.83, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01,
                    0.01, 0.01, 0.01]
  loss:
    depth_loss: ce
    flow_weight: 0.0  # Occ3D has no flow: flow targets are zero, flow_mask false
    # unweighted here; training replaces them by 1 / ln(train.class_balance + share) of each
    # class's share of the train windows' model-resolution targets (train_occ3d.label_weights' idea)
    class_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
data:
  batch_size: 1
  workers: 0
  augment: true
  cache: true
optim:
  lr: 5.0e-3
  warmup_steps: 20
train:
  max_minutes: 5.0
  class_balance: 1.2
  checkpoint_every_n_steps: 100
  log_every_n_steps: 10
