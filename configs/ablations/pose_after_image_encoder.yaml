# Ablation (paper Table 6: pose MLPs on the image-encoder bottleneck).
# Trained like the paper's ablations: a 10K-image subset of CAMERA train.
base: ../nocs.yaml
name: ablation_pose_after_image_encoder
model:
  pose_head: image
data:
  train_splits: [camera_train]
  max_train_samples: 10000
