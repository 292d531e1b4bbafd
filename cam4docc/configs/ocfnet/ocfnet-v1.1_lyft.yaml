# The reference's V1.1 network for Lyft Level 5 (OCFNet_in_Cam4DOcc_V1.1_lyft.py): its model
# section is V1.1's unchanged (896 x 1600 inputs, six cameras, the same grid); only the dataset
# differs, which the built root names. Task 1 (Lyft has boxes only).
base: ocfnet-v1.1.yaml
