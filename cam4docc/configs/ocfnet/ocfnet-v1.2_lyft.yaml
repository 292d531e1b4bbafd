# The reference's V1.2 network for Lyft Level 5 (OCFNet_in_Cam4DOcc_V1.2_lyft.py): V1.2's model.
base: ocfnet-v1.2.yaml
