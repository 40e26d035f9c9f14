# The `make demo` run: GlissandoConfig.demo() (64x64 crops, 512 points) trained on the
# synthetic NOCS-format set that `glissando demo` generates (2,000 training frames of 240
# instances per category, no distractors; glissando.demo.DEMO_DATA), sized for a 2-core CPU
# (2,580 steps took 13 min at 3.2 steps/s on an AVX-512 CPU, 2026-12-20, and with the NOCS-map
# head and the compiled Chamfer search 903 s at 2.86 steps/s on an AVX2 one, 2026-12-22).
# Measured results and the diagnosis behind every choice below: docs/results.md, Demo.
name: demo
seed: 0
model:
  preset: demo
  # Glissando-Net* (the paper's no-point-encoder variant): in this short CPU training the VAE
  # posterior collapsed to the prior (KL ~1e-6: z carried nothing) while the encoder made a
  # step 1.8x slower; --set model.point_encoder=true trains the full network.
  point_encoder: false
  input_masked: true        # the paper's input: background pixels set to 0
  image_norm: batch         # learned the category faster than GroupNorm from scratch
  num_categories: 6         # auxiliary category head (not in the paper): a direct category
  category_to_decoder: true # signal for the image encoder; the category feeds the decoder
  category_templates: true  # a learned point template per category + the decoder's deviation
  # The category is an input, as from a detector and as the category-mean baseline is given it
  # (not the paper's category-agnostic setting: there the head was right for ~85% of the unseen
  # objects and the wrong ~15% cost more Chamfer than the right ones saved; docs/results.md).
  category_input: true
  # Pose and scale from the U-Net (the paper's "image" ablation): 10deg10cm 10.8% vs 7.6% from
  # the point decoder's last layer in the same run; from Feature 1 (stride 8, 8 x 8 cells of the
  # 64-pixel crop) rather than the 2 x 2 bottleneck, which keeps where the handle or lens is.
  pose_head: image
  image_pose_source: feature1
  image_pose_pool: 8
  # Beyond the paper (docs/model.md, "Pose options"; docs/results.md, "Pose"): the rotation
  # relative to the crop centre's viewing ray (an egocentric rotation hides ~15 deg of it from
  # the crop), the symmetry axis and the spin as 12 bins, and size and depth as residuals from
  # the category means. Together: rotation 44.4 -> 31.1 deg, 10deg10cm 8.7% -> 12.8%,
  # translation 16.4 -> 14.6 cm (the category mean: 15.8) on camera_test.
  rotation_frame: allocentric
  rotation_repr: axis_twist
  pose_prior: true
  # A dense NOCS-map head on Feature 4, trained on the generator's _coord.png maps (a target at
  # every object pixel), its map pooled into the pose head's input: under 10 deg 19.8-24.0% ->
  # 30.7%, 10deg10cm 9.4-12.3% -> 14.9% on camera_test (docs/results.md, "Pose: a dense
  # NOCS-map head").
  nocs_head: true
  nocs_to_pose: true
data:
  dataset: nocs
  root: runs/demo/data
  train_splits: [camera_train]
  val_split: camera_val
  max_val_samples: 96
  num_workers: 1
  hierarchy_in_workers: true
  cache_windows: true      # decode each object's pixels once, not every epoch (~0.5 GB)
  augment: true           # colour and crop-box jitter: held-out instances, not memorised ones
loss:
  shape: chamfer          # the paper's other shape loss (its Tables 1-3 "Glissando-Net (Chamfer)")
  emd_method: auction
  # Squared Chamfer is ~100x smaller than the paper's EMD, and with the paper's weights the pose
  # term took over the shared image features (measured: shape loss flat); these weights let the
  # terms contribute comparable gradients.
  w_shape: 1000.0
  w_kld: 100000.0         # the paper's 1:100 shape:KL ratio (used with the point encoder)
  w_pose: 10.0
  pose_form: decoupled    # rotation gradient does not vanish while the depth is still off
  # The rotation as its own term under the evaluation's symmetry rule (axis distance, spin
  # cross-entropy); the pose term is then the translation alone.
  rotation_loss: axes
  w_rotation: 3.0
  # The size stays the category's training-set mean (model.pose_prior; the scale head's
  # zero-initialised output gets no gradient). The generator draws each size uniformly in a
  # per-category range, independent of the shape, so a masked crop reveals almost nothing of
  # it: the bound is 14.1% against the mean's 14.5% on camera_test, and with w_scale 1 the head
  # learned the training instances' sizes (15.5%, worse than the mean; docs/results.md, Pose).
  w_scale: 0.0
  w_category: 30.0
  w_nocs: 10.0            # the NOCS map's mean distance per visible pixel (NOCS units)
  symmetry: canonicalize
optim:
  optimizer: adam
  lr: 1.0e-3
  weight_decay: 0.0
  milestones: [9, 13]
  gammas: [0.3, 0.3]
  warmup_steps: 30
trainer:
  # 14 epochs (2,408 steps): with the NOCS-map head 15 epochs made `make demo` take 1,191 s on
  # a fresh clone on the 2-core AVX2 machine, 9 s under its 20 minutes (docs/results.md, Demo).
  max_epochs: 14
  batch_size: 32
  accelerator: cpu
  devices: 1
  strategy: auto
  precision: 32-true
  log_every_n_steps: 10
  checkpoint_every_n_steps: 100
  val_every_n_epochs: 5
  monitor: val/chamfer_x1000
  monitor_mode: min
