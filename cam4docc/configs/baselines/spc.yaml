# SPC (voxelisation of point-cloud prediction): depth net -> pseudo points -> range-image
# forecast (PCPNet manner) -> range-image GMO/GSO segmentation -> voxels
# (cam4docc.models.baselines.spc, docs/baselines.md). Trained stage by stage, each run starting
# from the previous run's checkpoint (the other parts are frozen):
#   cam4docc train --config spc --data BUILT --out runs/spc-depth
#   cam4docc train --config spc --data BUILT --out runs/spc-range \
#       model.spc.stage=forecast_range model.spc.init_from=runs/spc-depth/checkpoints/last.ckpt
#   cam4docc train --config spc --data BUILT --out runs/spc-chamfer optim.lr=6e-4 \
#       model.spc.stage=forecast_chamfer model.spc.init_from=runs/spc-range/checkpoints/last.ckpt
#   cam4docc train --config spc --data BUILT --out runs/spc-segment \
#       model.spc.stage=segment model.spc.init_from=runs/spc-chamfer/checkpoints/last.ckpt
#   cam4docc predict --ckpt runs/spc-segment/checkpoints/last.ckpt --data BUILT --out PRED --no-flow
# The paper pretrains PCPNet with the range loss for 40 epochs at lr 1e-3, then fine-tunes it
# with the Chamfer loss for 10 epochs at lr 6e-4 (set trainer.max_epochs / optim.lr per run).
# This preset is the tiny CPU size (64 x 112 images, 64 x 64 x 5 voxels at 1.6 m, 16 x 256
# range images); bound each run with trainer.max_minutes=N. Paper-size inputs:
#   --config paper model.name=spc model.spc.range_image=[32,1024] (and the stage keys)
base: ../ocfnet/tiny.yaml
model:
  name: spc
  spc:
    stage: depth
    point_stride: 1
    range_image: [16, 256]
    fov_degrees: [-25.0, 15.0]
    max_range: 60.0
    forecast_channels: 16
    segment_channels: 16
    mask_threshold: 0.5
    mask_weight: 1.0
    chamfer_points: 1024
