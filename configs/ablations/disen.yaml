# Ablation (paper Table 8: Glissando-Net_DisEn, encoder-side feature transform off).
# Trained like the paper's ablations: a 10K-image subset of CAMERA train.
base: ../nocs.yaml
name: ablation_disen
model:
  encoder_transform: false
data:
  train_splits: [camera_train]
  max_train_samples: 10000
