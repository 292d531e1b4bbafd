# OccProphet for Lyft Level 5, task 1 (OccProphet_4x1_inf-GMO_lyft-level5.py): its model section
# is the nuScenes one unchanged (448 x 800 inputs, six cameras, the same grid); only the dataset
# differs, which the built root names.
base: occprophet.yaml
