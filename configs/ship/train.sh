#!/usr/bin/env bash
# The recipe of the shipped models (models/README.md). Every step resumes:
# rerun the script after an interruption and it continues where it stopped.
#   STEPS1/STEPS2/STEPS3 set each stage's total steps.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=PASSIVE
STEPS1=${STEPS1:-1200}; STEPS2=${STEPS2:-300}; STEPS3=${STEPS3:-100}
[ -d data/synth_train ] || effiscene synth data/synth_train -n 1500 --seed 1 --size 256x832
[ -d data/synth_val ]   || effiscene synth data/synth_val -n 40 --seed 9001 --size 256x832

stage() {  # stage N OUT STEPS [--init CKPT]
  local n=$1 out=$2 steps=$3; shift 3
  if [ -f "$out/last.ckpt" ]; then
    effiscene train --stage "$n" --data data/synth_train --config "configs/ship/stage$n.toml" --out "$out" --steps "$steps" --resume
  else
    effiscene train --stage "$n" --data data/synth_train --config "configs/ship/stage$n.toml" --out "$out" --steps "$steps" "$@"
  fi
}
stage 1 runs/ship_s1 "$STEPS1"
stage 2 runs/ship_s2 "$STEPS2" --init runs/ship_s1/last.ckpt
stage 3 runs/ship_s3 "$STEPS3" --init runs/ship_s2/last.ckpt
effiscene export --ckpt runs/ship_s3/last.ckpt -o models/ --int8 --calib-data data/synth_val
