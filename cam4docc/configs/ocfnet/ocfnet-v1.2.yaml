# The reference's V1.2 network (OCFNet_in_Cam4DOcc_V1.2.py): V1.1 with the eight GMO categories as
# separate classes (use_separate_classes: 9 with free). The model side is V1.1's with a 9-class
# occupancy head (class weights 1 for free, 5 for each category); it needs labels with the eight
# categories (the builder's V1.2 labels: a root built with build.gmo_classes=eight).
base: ocfnet-v1.1.yaml
model:
  num_classes: 9
data:
  gmo_classes: eight   # read the root's eight GMO categories (model.num_classes follows: 9, 10 with GSO)
