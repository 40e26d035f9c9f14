# Ablation (paper Table 8: Glissando-Net_DisDe, decoder-side feature transform off).
# Trained like the paper's ablations: a 10K-image subset of CAMERA train.
base: ../nocs.yaml
name: ablation_disde
model:
  decoder_transform: false
data:
  train_splits: [camera_train]
  max_train_samples: 10000
