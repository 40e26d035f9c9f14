# Glissando-Net on NOCS, the paper's setting (section 4): CAMERA + Real training crops, 128x128
# input, 2048-point clouds, batch 128 (global, split across devices), 180 epochs, Adam lr 1e-4
# decayed x0.1 after epochs 100, 130 and 160, EMD shape loss, loss weights 1 / 100 / 100.
# Every value can be overridden: `glissando train configs/nocs.yaml --set trainer.max_epochs=3`.
name: nocs
seed: 0
model:
  preset: paper            # GlissandoConfig.paper(); any GlissandoConfig field may follow here
  # The paper's input: crops with the background masked out ("our model requires input
  # images with foreground objects masked", paper section "Qualitative Results on Objectron
  # Dataset"; NOCS crops are cut "using the ground truth mask"); the loaders blank it with the
  # object's mask, the Predictor with the masks it is given.
  input_masked: true
data:
  dataset: nocs
  root: data/NOCS
  train_splits: [camera_train, real_train]
  val_split: camera_val
  num_points: 2048
  num_workers: 8
loss:
  shape: emd               # emd | chamfer
  emd_method: auction      # the fast approximate EMD of glissando.ops (exact is the metric)
  w_shape: 1.0
  w_kld: 100.0
  w_pose: 100.0
  w_scale: 10.0
  symmetry: canonicalize   # canonicalize | none (see docs/training.md)
optim:
  optimizer: adam
  lr: 1.0e-4
  weight_decay: 0.0
  milestones: [100, 130, 160]   # epochs
  gammas: [0.1, 0.1, 0.1]       # lr factor applied at each milestone
trainer:
  max_epochs: 180
  batch_size: 128          # global batch: divided by devices x num_nodes
  accelerator: auto
  devices: 1
  num_nodes: 1
  strategy: auto
  precision: 32-true       # 16-mixed / bf16-mixed on GPUs
  log_every_n_steps: 50
  checkpoint_every_n_steps: 2000
  val_every_n_epochs: 1
