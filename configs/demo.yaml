# The `make demo` run: GlissandoConfig.demo() (64x64 crops, 512 points) trained on the small
# synthetic NOCS-format set that `glissando demo` generates (800 training frames), sized for a
# 2-core CPU (about 1.6 steps/s: 1188 steps in about 12 minutes). lr 3e-4 (measured: 1e-3 left
# the network on its "predict the mean" plateau for the whole run; 3e-4 leaves it within ~100
# steps), decayed x0.3 for the last epochs.
name: demo
seed: 0
model:
  preset: demo
data:
  dataset: nocs
  root: runs/demo/data
  train_splits: [camera_train]
  val_split: camera_val
  max_val_samples: 96
  num_workers: 1
  hierarchy_in_workers: true
loss:
  shape: chamfer          # EMD (auction) costs ~10x a demo step on 2 CPU cores; Chamfer is the
  emd_method: auction     # paper's other shape loss (its Tables 1-3 "Glissando-Net (Chamfer)")
  w_shape: 1.0
  w_kld: 100.0
  w_pose: 100.0
  w_scale: 10.0
  symmetry: canonicalize
optim:
  optimizer: adam
  lr: 3.0e-4
  weight_decay: 0.0
  milestones: [14]
  gammas: [0.3]
  warmup_steps: 30
trainer:
  max_epochs: 18
  batch_size: 32
  accelerator: cpu
  devices: 1
  strategy: auto
  precision: 32-true
  log_every_n_steps: 10
  checkpoint_every_n_steps: 100
  val_every_n_epochs: 6
  monitor: val/chamfer_x1000
  monitor_mode: min
