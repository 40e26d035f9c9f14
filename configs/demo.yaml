# The `make demo` run: GlissandoConfig.demo() (64x64 crops, 512 points) trained on the
# synthetic NOCS-format set that `glissando demo` generates (2,000 training frames of 240
# instances per category, no distractors; glissando.demo.DEMO_DATA), sized for a 2-core CPU
# (about 1.75 steps/s: ~1,300 steps in about 12.5 minutes). lr 3e-4 (1e-3 plateaued longer),
# decayed x0.3 for the last epochs; loss weights re-balanced for the squared Chamfer loss (below).
# Measured results and the diagnosis behind these choices: docs/results.md, Demo.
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
  augment: true           # colour and crop-box jitter: held-out instances, not memorised ones
loss:
  shape: chamfer          # EMD (auction) costs ~10x a demo step on 2 CPU cores; Chamfer is the
  emd_method: auction     # paper's other shape loss (its Tables 1-3 "Glissando-Net (Chamfer)")
  # Squared Chamfer is ~100x smaller than the paper's EMD, and with the paper's weights the pose
  # term took over the shared image features (measured: shape loss flat); these weights keep
  # the paper's shape:KL ratio (1:100) and let the three terms contribute comparable gradients.
  w_shape: 1000.0
  w_kld: 100000.0
  w_pose: 10.0
  w_scale: 1.0
  pose_form: decoupled    # rotation gradient does not vanish while the depth is still off
  symmetry: canonicalize
optim:
  optimizer: adam
  lr: 3.0e-4
  weight_decay: 0.0
  milestones: [5]
  gammas: [0.3]
  warmup_steps: 30
trainer:
  max_epochs: 7
  batch_size: 32
  accelerator: cpu
  devices: 1
  strategy: auto
  precision: 32-true
  log_every_n_steps: 10
  checkpoint_every_n_steps: 100
  val_every_n_epochs: 4
  monitor: val/chamfer_x1000
  monitor_mode: min
