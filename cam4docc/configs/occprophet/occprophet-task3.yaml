# OccProphet for task 3 (OccProphet_fp16_4x1_inf-GMO+fine-GSO.py: inflated GMO + fine GSO + free); the network is
# occprophet.yaml's (the engine sets model.num_classes from the task); precision: its fp16 = dict(loss_scale='dynamic').
base: occprophet.yaml
task: 3
trainer:
  precision: 16-mixed
