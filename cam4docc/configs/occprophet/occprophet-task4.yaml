# OccProphet for task 4 (OccProphet_fp16_4x1_fine-GMO+fine-GSO_nuscenes_nuscenes-occ.py: fine GMO + fine GSO + free); the network is
# occprophet.yaml's (the engine sets model.num_classes from the task); precision: its fp16 = dict(loss_scale='dynamic').
base: occprophet.yaml
task: 4
trainer:
  precision: 16-mixed
