# BEV-OCFNet (the former PowerBEV-3D stand-in; PowerBEV-3D itself is powerbev_tiny.yaml / powerbev.yaml):
# OCFNet's parts making a PowerBEV-style BEV forecast (segmentation + 2D backward centripetal flow,
# trained on BEV-projected labels and flow) lifted to 3D over the height band
# [model.bev.z_low, model.bev.z_high] (metres, present LIDAR_TOP frame; the ground is at
# -1.84 m): cam4docc.models.baselines.bev_ocfnet. Scored on GMO only, as the paper does.
# PowerBEV has no depth supervision: depth_weight 0. This preset is the tiny CPU size (64 x 64
# BEV cells at 1.6 m, where the band is the one model voxel [-1.8, -0.2) m); bound it with
# trainer.max_minutes=N.
# Paper size (ResNet-50 + FPN, 896 x 1600, 128 x 128 cells at 0.8 m, band [-1.8, 0.6) m):
#   cam4docc train --config paper --data BUILT model.name=bev_ocfnet model.loss.depth_weight=0
base: ../ocfnet/tiny.yaml
model:
  name: bev_ocfnet
  bev:
    z_low: -1.84
    z_high: 0.36
  loss:
    depth_weight: 0.0
