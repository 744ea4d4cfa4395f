# rgbd-pose train-seg --config config/train_seg_lite.yaml (keys: model/offline/train.py TrainSegConfig)
net: lite
epochs: 20
batch_size: 4
lr: 0.001
background_weight: 0.3
augment: true
seed: 0
