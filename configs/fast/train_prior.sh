#!/usr/bin/env bash
# The FastFlowCNN fine-tuned with its match's zero-motion prior on (configs/fast/stage1_prior.toml,
# issue 12's textureless bar), from the newest round's mean: runs/fast_w9_avg.ckpt, else
# runs/fast_w8_avg.ckpt (models/fast_flow.pt; cp it there in a clean checkout). Resumable in
# runs/fast_prior; at the end the mean of its last five checkpoints (configs/fast/mean_inputs.sh)
# is runs/fast_prior_avg.ckpt, for benchmarks/measure_fast.sh.
#   STEPS   total steps (default 1,500: 25 min here)
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=PASSIVE
STEPS=${STEPS:-1500}; OUT=runs/fast_prior
INIT=runs/fast_w9_avg.ckpt; [ -f "$INIT" ] || INIT=runs/fast_w8_avg.ckpt
if [ -f "$OUT/last.ckpt" ]; then
  effiscene train --stage 1 --data data/synth_train --out "$OUT" --steps "$STEPS" --resume
else
  [ -f "$INIT" ] || { echo "error: $INIT: no such file (cp models/fast_flow.pt $INIT)" >&2; exit 2; }
  effiscene train --stage 1 --data data/synth_train --config configs/fast/stage1_prior.toml --init "$INIT" \
    --out "$OUT" --steps "$STEPS"
fi
mapfile -t LAST5 < <(bash configs/fast/mean_inputs.sh "$OUT" "$STEPS")
[ ${#LAST5[@]} -eq 5 ] || exit 2
effiscene ckpt average runs/fast_prior_avg.ckpt flow "${LAST5[@]}"
