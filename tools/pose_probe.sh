#!/bin/bash
# A pose probe (docs/results.md, "Pose: why the demo network does not learn it"): the demo config
# with the rotation term isolated (shape, category and scale weights 0) on the non-symmetric
# categories, a constant lr, validation every 2 epochs on camera_val; learning curves in
# runs/probes/NAME/metrics.csv (tools/learning_curves.py).
# Usage: tools/pose_probe.sh NAME [KEY=VALUE ...]   (environment: DATA=runs/demo/data, STEPS=600)
set -euo pipefail
name=$1
shift
cd "$(dirname "$0")/.."
mkdir -p runs/probes
.venv/bin/glissando train configs/demo.yaml --out "runs/probes/$name" --set \
  "data.root=${DATA:-runs/demo/data}" 'data.categories=[camera,laptop,mug]' \
  "trainer.max_steps=${STEPS:-600}" trainer.max_epochs=1000 trainer.val_every_n_epochs=2 \
  data.max_val_samples=null loss.w_shape=0 loss.w_category=0 loss.w_scale=0 \
  'optim.milestones=[]' 'optim.gammas=[]' trainer.checkpoint_every_n_steps=1000 \
  trainer.monitor=val/rot_err_deg trainer.monitor_mode=min trainer.progress_bar=text "$@" \
  > "runs/probes/$name.log" 2>&1
