# rgbd-pose train-seg --config config/train_seg_lite_rgbd.yaml (keys: model/offline/train.py TrainSegConfig)
# The lite SegNet with the depth image's surface normals as 3 more input channels (model/inference/segnet.py):
# the demo objects are drawn in a random colour per scene, so their shape is what tells them apart.
net: lite
epochs: 20
batch_size: 4
lr: 0.001
background_weight: 0.3
depth_input: normals
augment: true
seed: 0
