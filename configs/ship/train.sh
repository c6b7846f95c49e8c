#!/usr/bin/env bash
# The recipe of the shipped models (models/README.md gives the exact history of the
# shipped weights). Every step resumes: rerun after an interruption and it continues.
#   STEPS1A / STEPS1 / STEPS2 / STEPS3 set each stage's total steps.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=PASSIVE
STEPS1A=${STEPS1A:-1000}; STEPS1=${STEPS1:-600}; STEPS2=${STEPS2:-400}; STEPS3=${STEPS3:-300}
[ -d data/synth_train ] || effiscene synth data/synth_train -n 1500 --seed 1 --size 256x832
[ -d data/synth_val ]   || effiscene synth data/synth_val -n 40 --seed 9001 --size 256x832

run() {  # run STAGE CONFIG OUT STEPS [--init CKPT]
  local n=$1 cfg=$2 out=$3 steps=$4; shift 4
  if [ -f "$out/last.ckpt" ]; then
    effiscene train --stage "$n" --data data/synth_train --out "$out" --steps "$steps" --resume  # saved config
  else
    effiscene train --stage "$n" --data data/synth_train --config "$cfg" --out "$out" --steps "$steps" "$@"
  fi
}
run 1 configs/ship/stage1a.toml runs/ship_s1a "$STEPS1A"                              # 64x224
run 1 configs/ship/stage1.toml  runs/ship_s1c "$STEPS1" --init runs/ship_s1a/last.ckpt  # 128x416
run 2 configs/ship/stage2.toml  runs/ship_s2  "$STEPS2" --init runs/ship_s1c/last.ckpt
run 3 configs/ship/stage3.toml  runs/ship_s3  "$STEPS3" --init runs/ship_s2/last.ckpt
effiscene export --ckpt runs/ship_s3/last.ckpt -o models/ --int8 --calib-data data/synth_val
