# The reproduction benchmark's base config: the paper network in the paper's setting
# (configs/nocs_synthetic.yaml: point encoder in training, category-agnostic, pose after the
# shape decoder, EMD shape loss), sized for a 2-core CPU, with loss weights rebalanced below. Every
# variant of `glissando reproduce` is this file plus the `--set` overrides that
# glissando.reproduce.benchmark.VARIANTS lists; every variant trains the same number of steps.
#
# Reductions from the paper config (docs/reproduction.md lists them with the reasons):
#   model.preset demo   64x64 crops (paper 192x256), 512 points (2048 in training, 10,000
#                       at inference), U-Net base width 8 (paper 64), SA / transform / decoder
#                       widths about 1/4 to 1/8 of the paper's (GlissandoConfig.demo()); the
#                       paper's latent length 256 is kept
#   data                the synthetic NOCS-format benchmark (docs/reproduction.md), CAMERA-like
#                       train split only; no validation during training (the test split is
#                       evaluated once at the end)
#   optim               lr 1e-3 after a 30-step warm-up, constant (paper: 1e-4 for 180 epochs of
#                       batch 128, decayed x0.1 at 100 / 130 / 160 epochs): a few thousand
#                       steps cannot use the paper's rate and decay
#   trainer             batch 32 (paper 128), a fixed number of steps
base: ../nocs_synthetic.yaml
name: reproduce
seed: 0
model:
  preset: demo
  latent_dim: 256
data:
  root: runs/reproduce/data
  train_splits: [camera_train]
  val_split: null
  num_points: null          # the model's 512
  num_workers: 1
  cache_windows: true       # decoded pixels kept in the worker: identical samples, 4x faster
loss:
  # The paper's weights (1 / 100 / 100 / 10) at this scale: the shape loss stayed flat for 1,000
  # steps (EMD 0.105 -> 0.105) while the pose term (100 x 0.3) took the shared features, and the
  # network scored Chamfer x1000 12.5 against the baseline's 2.9 (docs/reproduction.md; the
  # paper_loss_weights row). These are the demo's ratios moved to EMD's scale (EMD ~ 10x the
  # squared Chamfer the demo trains on): shape 100 (kl 100x that, the paper's 1:100), pose 10,
  # scale 1.
  w_shape: 100.0
  w_kld: 10000.0
  w_pose: 10.0
  w_scale: 1.0
optim:
  lr: 1.0e-3
  milestones: []
  gammas: []
  warmup_steps: 30
trainer:
  max_epochs: 1000          # the step count below ends every run
  max_steps: 1000
  batch_size: 32
  accelerator: cpu
  log_every_n_steps: 20
  checkpoint_every_n_steps: 100
