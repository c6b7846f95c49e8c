#!/usr/bin/env bash
# The record of FastFlowCNN rounds 1-5 (issue 13; models/README.md has their figures): a chain
# of five runs, about 6 h here. Round 6 (configs/fast/train.sh) replaces it with one run. Each run
# resumes: rerun after an interruption and it continues from its last.ckpt. STEPS* set the
# runs' total steps.
#   Round 1 (runs/fast_r1): photometric losses alone, from scratch (barely learned; kept for the record).
#   Round 2 (runs/fast_d2): distillation of the shipped RAFT-small FlowCNN alone (L_t), from
#            scratch; the teacher's flows are computed once into runs/teacher_raft_128x416 on the
#            first start (about 15 min here), then 4,000 steps (76 min here). The mean of the last five
#            checkpoints was the named candidate; the tuning split picked the last one. Round 3 resumed
#            it to 4,500 steps.
#   Round 3 (runs/fast_d3): round 2's run at step 4,500 forked (`effiscene ckpt fork`, optimiser
#            state kept) with data.still_pairs = 0.1 (a tenth of the samples are pairs in which
#            nothing moves, targets zero: the textureless bar of issue 12), then resumed to STEPS3
#            (12,000).
#   Round 4 (runs/fast_d4): round 3 at step 12,000 forked with loss.teacher_occluded = 1 (the
#            teacher's inconsistent pixels teach too: by L_t alone nothing shaped the occluded
#            fifth of the street pixels), resumed to STEPS4.
#   Round 5 (runs/fast_w5): round 4's last checkpoint grown to the wide preset (`effiscene ckpt
#            widen`: it starts from exactly what the small net computes), then trained with a
#            fresh optimiser (configs/fast/stage1_wide.toml) to STEPS5. Its last checkpoint is
#            exported.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=PASSIVE
STEPS1=${STEPS1:-0}; STEPS2=${STEPS2:-4500}; STEPS3=${STEPS3:-12000}; STEPS4=${STEPS4:-12750}; STEPS5=${STEPS5:-6000}
[ -d data/synth_train ] || effiscene synth data/synth_train -n 1500 --seed 1 --size 256x832

run() {  # run CONFIG OUT STEPS
  local cfg=$1 out=$2 steps=$3
  [ "$steps" -gt 0 ] || return 0
  if [ -f "$out/last.ckpt" ]; then
    effiscene train --stage 1 --data data/synth_train --out "$out" --steps "$steps" --resume
  else
    effiscene train --stage 1 --data data/synth_train --config "$cfg" --out "$out" --steps "$steps"
  fi
}
run configs/fast/stage1_r1.toml      runs/fast_r1 "$STEPS1"
run configs/fast/stage1_distill.toml runs/fast_d2 "$STEPS2"
[ -d runs/fast_d3 ] || effiscene ckpt fork runs/fast_d2 runs/fast_d3 data.still_pairs=0.1
effiscene train --stage 1 --data data/synth_train --out runs/fast_d3 --steps "$STEPS3" --resume
[ -d runs/fast_d4 ] || effiscene ckpt fork runs/fast_d3 runs/fast_d4 loss.teacher_occluded=1.0
effiscene train --stage 1 --data data/synth_train --out runs/fast_d4 --steps "$STEPS4" --resume
[ -f runs/fast_w5_init.ckpt ] || effiscene ckpt widen runs/fast_d4/last.ckpt runs/fast_w5_init.ckpt --preset wide
if [ -f runs/fast_w5/last.ckpt ]; then
  effiscene train --stage 1 --data data/synth_train --out runs/fast_w5 --steps "$STEPS5" --resume
else
  effiscene train --stage 1 --data data/synth_train --config configs/fast/stage1_wide.toml \
    --init runs/fast_w5_init.ckpt --out runs/fast_w5 --steps "$STEPS5"
fi
python benchmarks/make_fast_models.py runs/fast_models --ckpt runs/fast_w5/last.ckpt --int8 --calib-data data/synth_train
