# Ablation (ours: scale head off (constant default_scale); scale term off).
# Trained like the paper's ablations: a 10K-image subset of CAMERA train.
base: ../nocs.yaml
name: ablation_no_scale_head
model:
  scale_head: false
loss:
  w_scale: 0.0
data:
  train_splits: [camera_train]
  max_train_samples: 10000
