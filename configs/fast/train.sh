#!/usr/bin/env bash
# FastFlowCNN rounds 6 to 9 and four fine-tunes (issues 12-13; models/README.md has their figures). Round 6: the wide preset trained from
# scratch in one run (configs/fast/stage1_w6.toml) by distillation of the shipped RAFT-small
# FlowCNN, with what rounds 2-5 found (configs/fast/train_chain.sh is their record) switched on
# from step 0. The teacher's flows are computed once into runs/teacher_raft_128x416 on the first
# start (5 min here on 2026-12-21). Rerun after an interruption and it resumes from
# runs/fast_w6/last.ckpt.
#   STEPS6   total steps of the run (default 6,500).
#   INIT6    a checkpoint to start round 6 from instead of scratch when runs/fast_w6 does not
#            exist yet (fresh optimiser).
# At the end of round 6 the mean of its last five checkpoints (the candidate, named before any
# probe) is written to runs/fast_w6_avg.ckpt; a round whose mean exists is not run again.
# Round 7 (configs/fast/stage1_w7.toml) trains on from that mean with a fresh optimiser, the lr
# back at 3e-4, and resumes from runs/fast_w7/last.ckpt the same way.
#   STEPS7   total steps of round 7 (default 6,500).
# Rounds 8 and 9 are round 7's config again with seeds 8 and 9, each from the previous round's
# mean, resumable in runs/fast_w8 and runs/fast_w9.
#   STEPS8, STEPS9   total steps of rounds 8 and 9 (default 6,500 each).
# Then round 9's mean, runs/fast_w9_avg.ckpt, is fine-tuned 1,500 steps with the match's
# zero-motion prior on (configs/fast/train_prior.sh, resumable in runs/fast_prior), and that mean,
# runs/fast_prior_avg.ckpt, 1,500 more steps at the working size it runs at (192x640 crops,
# configs/fast/stage1_192.toml through finetune.sh, resumable in runs/fast_192; STEPS192 its total).
# That mean, runs/fast_192_avg.ckpt, is fine-tuned 1,000 steps with three times the textureless
# still pairs (configs/fast/stage1_flat.toml, resumable in runs/fast_flat; STEPSFLAT its total).
# That mean, runs/fast_flat_avg.ckpt, is fine-tuned 1,000 steps more with L_z, the squared flow
# of the still pairs, beside L_t (configs/fast/stage1_still.toml, resumable in runs/fast_still;
# STEPSSTILL its total). That mean, runs/fast_still_avg.ckpt, is exported to runs/fast_models and is
# what models/fast_flow.pt keeps (configs/ship/flow_nets.sh copies it there and exports it as
# models/flow.onnx, the default FlowCNN). From a clean checkout this takes about 11.1 h here
# (round 6: 101 min, round 7: 119 min, round 8: 120 min, round 9: 126 min, the prior fine-tune:
# 26 min, the working-size one: 63 min, the textureless one: 62 min beside another run, the L_z
# one: 49 min); to skip it all, cp models/fast_flow.pt runs/fast_still_avg.ckpt first (a mean
# already there is kept).
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=PASSIVE
STEPS6=${STEPS6:-6500}; INIT6=${INIT6:-}
[ -d data/synth_train ] || effiscene synth data/synth_train -n 1500 --seed 1 --size 256x832
STEPS7=${STEPS7:-6500}; STEPS8=${STEPS8:-6500}; STEPS9=${STEPS9:-6500}; STEPS192=${STEPS192:-1500}
STEPSFLAT=${STEPSFLAT:-1000}; STEPSSTILL=${STEPSSTILL:-1000}
train_round() {  # train_round N CONFIG INIT STEPS [OPTIONS...]: round N in runs/fast_wN (resumed
  # if begun; INIT and OPTIONS apply to a new start only), then the mean of its last five
  # checkpoints, steps STEPS-1000 to STEPS (configs/fast/mean_inputs.sh), into runs/fast_wN_avg.ckpt
  local n=$1 config=$2 init=$3 steps=$4 out=runs/fast_w$1; shift 4
  if [ -f "$out/last.ckpt" ]; then
    effiscene train --stage 1 --data data/synth_train --out "$out" --steps "$steps" --resume
  else
    effiscene train --stage 1 --data data/synth_train --config "$config" ${init:+--init "$init"} \
      --out "$out" --steps "$steps" "$@"
  fi
  mapfile -t LAST5 < <(bash configs/fast/mean_inputs.sh "$out" "$steps")
  [ ${#LAST5[@]} -eq 5 ] || exit 2
  effiscene ckpt average "runs/fast_w${n}_avg.ckpt" flow "${LAST5[@]}"
}
if [ ! -f runs/fast_still_avg.ckpt ] && [ ! -f runs/fast_flat_avg.ckpt ] && [ ! -f runs/fast_192_avg.ckpt ] \
   && [ ! -f runs/fast_prior_avg.ckpt ] && [ ! -f runs/fast_w9_avg.ckpt ]; then
  if [ ! -f runs/fast_w8_avg.ckpt ]; then
    if [ ! -f runs/fast_w7_avg.ckpt ]; then
      [ -f runs/fast_w6_avg.ckpt ] || train_round 6 configs/fast/stage1_w6.toml "$INIT6" "$STEPS6"
      train_round 7 configs/fast/stage1_w7.toml runs/fast_w6_avg.ckpt "$STEPS7"
    fi
    train_round 8 configs/fast/stage1_w7.toml runs/fast_w7_avg.ckpt "$STEPS8" --seed 8
  fi
  train_round 9 configs/fast/stage1_w7.toml runs/fast_w8_avg.ckpt "$STEPS9" --seed 9
fi
if [ ! -f runs/fast_still_avg.ckpt ] && [ ! -f runs/fast_flat_avg.ckpt ] && [ ! -f runs/fast_192_avg.ckpt ]; then
  [ -f runs/fast_prior_avg.ckpt ] || bash configs/fast/train_prior.sh
  INIT=runs/fast_prior_avg.ckpt bash configs/fast/finetune.sh configs/fast/stage1_192.toml runs/fast_192 "$STEPS192"
fi
if [ ! -f runs/fast_still_avg.ckpt ] && [ ! -f runs/fast_flat_avg.ckpt ]; then
  INIT=runs/fast_192_avg.ckpt bash configs/fast/finetune.sh configs/fast/stage1_flat.toml runs/fast_flat "$STEPSFLAT"
fi
if [ ! -f runs/fast_still_avg.ckpt ]; then
  INIT=runs/fast_flat_avg.ckpt bash configs/fast/finetune.sh configs/fast/stage1_still.toml runs/fast_still "$STEPSSTILL"
fi
python benchmarks/make_fast_models.py runs/fast_models --ckpt runs/fast_still_avg.ckpt --int8 --calib-data data/synth_train
