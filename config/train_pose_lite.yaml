# rgbd-pose train-pose --config config/train_pose_lite.yaml (keys: model/offline/train.py TrainPoseConfig)
net: lite
n_anchors: 60
epochs: 20
batch_size: 8
lr: 0.0003
lr_schedule: paper
# L_rank (model/offline/losses.py): trains the lowest-sigma choice directly; beyond the paper.
ranking_weight: 1.0
augment: true
min_visib_fract: 0.2
# Symmetric objects match points by nearest neighbour: A x M x M distances per
# instance. 200 model points keep that to 2.4 M per instance for 60 anchors.
n_model_points: 200
val_fraction: 0.1
seed: 0
