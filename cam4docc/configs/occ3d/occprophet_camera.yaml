# OccProphet on the Occ3D protocol's camera track (docs/occ3d.md, "The camera track"): the camera
# OCFNet's image side, lifting, grid (50 x 50 x 4 model voxels of 1.6 m) and warp
# (ocfnet_camera.yaml), with OccProphet's Observer / Forecaster / Refiner at 8 channels (one
# attention head per 8 channels), as occprophet/occprophet-tiny.yaml, but two UNet levels: a
# third halves the 4-voxel-high grid to one cell (the zoo entry was trained with two).
base: ocfnet_camera.yaml
model:
  name: occprophet
  warp: resample
  occprophet:
    embed_channels: 8
    channels_per_head: 8
    window_size: 7
    levels: 2
