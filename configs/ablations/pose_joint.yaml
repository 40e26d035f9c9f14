# Ablation (paper Table 6: pose in a single joint MLP).
# Trained like the paper's ablations: a 10K-image subset of CAMERA train.
base: ../nocs.yaml
name: ablation_pose_joint
model:
  pose_head: joint
data:
  train_splits: [camera_train]
  max_train_samples: 10000
