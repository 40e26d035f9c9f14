# Ablation (paper Table 5): latent code size 128 (the paper's default is 256).
# Trained like the
# paper's ablations: a 10K-image subset of CAMERA train, validated on CAMERA val.
base: ../nocs.yaml
name: ablation_latent_128
model:
  latent_dim: 128
data:
  train_splits: [camera_train]
  max_train_samples: 10000
