# OccProphet for task 2 (OccProphet_4x1_fine-GMO_nuscenes-occ.py: fine-grained GMO vs the rest); the network is
# occprophet.yaml's (the engine sets model.num_classes from the task); precision: float32 as its config.
base: occprophet.yaml
task: 2
trainer:
  precision: "32"
