# Static world (OpenOccupancy-C): a present-only camera occupancy model whose t = 0 estimate is
# the forecast of every future step (cam4docc.models.baselines.static_world). Trained on the
# t = 0 labels only (CE + depth), no flow. This preset is the tiny CPU size of the OCFNet tiny
# run (synthetic world, tests, demo); bound it with trainer.max_minutes=N.
# Paper size (ResNet-50 + FPN, 896 x 1600, 128 x 128 x 10 voxels, 15 epochs, 8 GPUs):
#   cam4docc train --config paper --data BUILT model.name=static_world
base: ../ocfnet/tiny.yaml
model:
  name: static_world
