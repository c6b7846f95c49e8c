#!/usr/bin/env bash
# The recipe of the shipped models (models/README.md gives the exact history of the
# shipped weights, which ran some of these steps side by side). Every step resumes: rerun
# after an interruption and it continues. STEPS* set each run's total steps.
#   Round 1: stage 1 at 64x224 (1a), then 128x416; round 2: stage 1 continued, stage 2
#   and 3 with the RfM motion-evidence rule; round 3: the cost-volume DepthCNN; export
#   round 4: FlowCNN continued alone; export with the int8 twins. (The
#   depth-only runs of configs/ship/stage1_depth*.toml were tried beside it and not kept:
#   models/README.md.)
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=PASSIVE
STEPS1A=${STEPS1A:-850}; STEPS1=${STEPS1:-300}; STEPS1L=${STEPS1L:-1000}
STEPS2=${STEPS2:-150}; STEPS3=${STEPS3:-150}; STEPSV=${STEPSV:-4000}; STEPS1C=${STEPS1C:-2000}
STEPS4=${STEPS4:-3000}
SHIP=${SHIP:-runs/r4_s2/last.ckpt}  # exported to models/: stage 3 (runs/r3_s3) was measured and not shipped (models/README.md)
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
# round 1
run 1 configs/ship/stage1a.toml     runs/ship_s1a  "$STEPS1A"                              # 64x224
run 1 configs/ship/stage1.toml      runs/ship_s1c  "$STEPS1"  --init runs/ship_s1a/last.ckpt  # 128x416
# round 2
run 1 configs/ship/stage1_long.toml  runs/r2_s1     "$STEPS1L" --init runs/ship_s1c/last.ckpt
run 2 configs/ship/stage2_ev.toml    runs/r2_s2     "$STEPS2"  --init runs/r2_s1/last.ckpt
run 3 configs/ship/stage3_ev.toml    runs/r2_s3     "$STEPS3"  --init runs/r2_s2/last.ckpt  # measured, not shipped
# round 3: the cost-volume DepthCNN from scratch (depth only), merged with round 2's FlowCNN,
# then RfM (stage 2) and the joint stage 3 on the new F^r
run 1 configs/ship/stage1_volume.toml runs/r3_vol   "$STEPSV"
[ -f runs/r3_merged.ckpt ] || python configs/ship/merge_nets.py runs/r3_merged.ckpt runs/r2_s2/last.ckpt depth=runs/r3_vol/last.ckpt
run 2 configs/ship/stage2_vol.toml   runs/r3_s2     "$STEPS2"  --init runs/r3_merged.ckpt
run 3 configs/ship/stage3_vol.toml   runs/r3_s3     "$STEPS3"  --init runs/r3_s2/last.ckpt  # measured, not shipped
# FlowCNN: round 2's stage 1 resumed with its own optimizer state (a fresh Adam state from
# --init set F^o back: configs/ship/stage1_flow_r3.toml), then RfM again on the new F^o
[ -d runs/r3_s1c ] || cp -r runs/r2_s1 runs/r3_s1c
effiscene train --stage 1 --data data/synth_train --out runs/r3_s1c --steps "$STEPS1C" --resume
[ -f runs/r3_merged2.ckpt ] || python configs/ship/merge_nets.py runs/r3_merged2.ckpt runs/r3_merged.ckpt flow=runs/r3_s1c/last.ckpt
run 2 configs/ship/stage2_vol.toml   runs/r3_s2b    "$STEPS2"  --init runs/r3_merged2.ckpt
# round 4: FlowCNN alone, stage 1 continued from round 3's FlowCNN with a fresh Adam state
# and an lr warm-up (configs/ship/stage1_flow_r4.toml; the shipped run started from
# models/weights.pt, the export of runs/r3_s2b, whose FlowCNN is the same), then RfM again
# on the new F^o. (The first round-4 run, resumed from runs/r3_s1c's optimizer state with
# configs/ship/fork_run.py, was lost with its machine; the convex-upsampling head of
# configs/ship/stage1_convex.toml was tried and not kept.)
run 1 configs/ship/stage1_flow_r4.toml runs/r4b_s1  "$STEPS4" --init runs/r3_s2b/last.ckpt
# the shipped FlowCNN is the mean of the last six checkpoints (steps 2,500-3,000)
[ -f runs/r4_avg.ckpt ] || python configs/ship/average_nets.py runs/r4_avg.ckpt flow \
  runs/r4b_s1/step_0002{5,6,7,8,9}00.ckpt runs/r4b_s1/last.ckpt
[ -f runs/r4_merged.ckpt ] || python configs/ship/merge_nets.py runs/r4_merged.ckpt runs/r3_s2b/last.ckpt flow=runs/r4_avg.ckpt
run 2 configs/ship/stage2_vol.toml   runs/r4_s2     "$STEPS2"  --init runs/r4_merged.ckpt
effiscene export --ckpt "$SHIP" -o models/ --size 128x416 --int8 --calib-data data/synth_train  # calibration images from training data, never validation
