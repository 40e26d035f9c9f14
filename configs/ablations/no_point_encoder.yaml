# Ablation (paper Tables 1-3, 8: Glissando-Net*, no point-cloud encoder (z = 0 always)).
# Trained like the paper's ablations: a 10K-image subset of CAMERA train.
base: ../nocs.yaml
name: ablation_no_point_encoder
model:
  point_encoder: false
loss:
  w_kld: 0.0
data:
  train_splits: [camera_train]
  max_train_samples: 10000
