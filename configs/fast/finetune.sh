#!/usr/bin/env bash
# Fine-tune the newest FastFlowCNN round's mean with another config, resumably:
#   bash configs/fast/finetune.sh CONFIG RUN [STEPS]
# from $INIT (default: round 9's mean runs/fast_w9_avg.ckpt, from configs/fast/train.sh), into RUN (runs/...), STEPS total (default 1,500); a rerun resumes from
# RUN/last.ckpt. At the end the mean of its last five checkpoints (configs/fast/mean_inputs.sh) is
# RUN_avg.ckpt, for benchmarks/measure_fast.sh. The fine-tunes:
#   configs/fast/stage1_prior.toml  the match's zero-motion prior on (issue 12, textureless pairs):
#                                   runs/fast_prior, 1,500 steps (26 min here); train_prior.sh. Its
#                                   mean is the working-size fine-tune's INIT
#   configs/fast/stage1_192.toml    trained at the working size it runs at, 192x624, from the
#                                   128x416 teacher cache resized (data.teacher_size): runs/fast_192
#                                   1,500 steps (63 min here, 0.40 steps/s): INIT=runs/fast_prior_avg.ckpt.
#                                   Its mean is models/fast_flow.pt since 2026-12-22
#   configs/fast/stage1_flat.toml   three times the textureless still pairs (15 % of the samples):
#                                   runs/fast_flat, 1,000 steps (62 min here beside other runs):
#                                   INIT=runs/fast_192_avg.ckpt (models/fast_flow.pt copied)
#   configs/fast/stage1_still.toml  stage1_flat.toml plus L_z, the squared flow of the still pairs
#                                   (loss.lambda_z): runs/fast_still, 1,000 steps,
#                                   INIT=runs/fast_flat_avg.ckpt
#   configs/fast/stage1_still_z10.toml  the same with lambda_z = 10: runs/fast_z10, 500 steps,
#                                   INIT=runs/fast_still_avg.ckpt (measured, not kept)
#   configs/fast/stage1_pad.toml    stage1_still.toml with the edge border (model.flow_pad = "edge"):
#                                   runs/fast_pad, 1,000 steps, INIT=runs/fast_still_avg.ckpt (stopped at 330:
#                                   too slow a recovery)
#   configs/fast/stage1_pad416.toml the same relearnt at 128x416 with round 7's lr schedule:
#                                   runs/fast_pad416, 2,000 steps, INIT=runs/fast_still_avg.ckpt
set -euo pipefail
cd "$(dirname "$0")/../.."
[ $# -ge 2 ] || { echo "usage: $0 CONFIG RUN [STEPS]" >&2; exit 2; }
CONFIG=$1; OUT=$2; STEPS=${3:-1500}
export OMP_WAIT_POLICY=PASSIVE
INIT=${INIT:-runs/fast_w9_avg.ckpt}
if [ -f "$OUT/last.ckpt" ]; then
  effiscene train --stage 1 --data data/synth_train --out "$OUT" --steps "$STEPS" --resume
else
  [ -f "$CONFIG" ] || { echo "error: $CONFIG: no such file" >&2; exit 2; }
  [ -f "$INIT" ] || { echo "error: $INIT: no such file (cp models/fast_flow.pt $INIT)" >&2; exit 2; }
  effiscene train --stage 1 --data data/synth_train --config "$CONFIG" --init "$INIT" --out "$OUT" --steps "$STEPS"
fi
mapfile -t LAST5 < <(bash configs/fast/mean_inputs.sh "$OUT" "$STEPS")
[ ${#LAST5[@]} -eq 5 ] || exit 2
effiscene ckpt average "${OUT}_avg.ckpt" flow "${LAST5[@]}"
