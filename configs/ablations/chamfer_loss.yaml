# Ablation (paper Tables 1-3: Chamfer instead of EMD as the shape loss).
# Trained like the paper's ablations: a 10K-image subset of CAMERA train.
base: ../nocs.yaml
name: ablation_chamfer_loss
loss:
  shape: chamfer
data:
  train_splits: [camera_train]
  max_train_samples: 10000
