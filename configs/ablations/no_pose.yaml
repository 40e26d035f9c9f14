# Ablation (paper Table 6: no pose network (shape only; pose loss off)).
# Trained like the paper's ablations: a 10K-image subset of CAMERA train.
base: ../nocs.yaml
name: ablation_no_pose
model:
  pose_head: none
loss:
  w_pose: 0.0
  w_scale: 0.0
trainer:
  monitor: val/chamfer_x1000
data:
  train_splits: [camera_train]
  max_train_samples: 10000
