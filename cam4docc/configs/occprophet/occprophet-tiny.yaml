# A CPU-sized OccProphet for the synthetic world: the tiny OCFNet's image side, lifting, grid
# (64 x 64 x 5 at 1.6 m) and warp (ocfnet/tiny.yaml), with OccProphet's Observer / Forecaster /
# Refiner per stream at 8 channels (one attention head per 8 channels) and its one-scale heads.
# Its own warp is left out here (warp: resample, ours): OccProphet's writes 4 voxels per past
# volume, and the tiny models are compared at what they can see.
base: ../ocfnet/tiny.yaml
model:
  name: occprophet
  occprophet:
    embed_channels: 8
    channels_per_head: 8
    window_size: 7
    levels: 3
