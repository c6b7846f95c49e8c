#!/usr/bin/env bash
# The recipe of the shipped models: every run on the path to the weights in models/
# (models/README.md gives each run's measurements and the runs tried and not kept).
# Every step resumes or is skipped when its output exists: rerun after an interruption
# and it continues. STEPS* set each run's total steps.
#   Round 1: stage 1 at 64x224 (1a), then at 128x416.
#   Round 2: stage 1 continued, stage 2 with the RfM motion-evidence rule.
#   Round 3: the cost-volume DepthCNN (depth only), merged with round 2's networks;
#            round 2's stage 1 resumed with its own optimizer state; stage 2 on both.
#   Round 4: FlowCNN alone with an lr warm-up, the mean of its last six checkpoints,
#            stage 2 on it; export with the int8 twins.
#   Round 5: PoseNet (the -dnn variant) alone, regressing the PnP poses of round 4's exported
#            pipeline (targets computed once into runs/pose_targets), merged into round 4's
#            checkpoint; export again (the other networks come out equal to float rounding:
#            flow.onnx 1.5e-5 px from the round-4 file, depth and RfM byte-identical).
#   Round 6 on: the CPU-shaped FastFlowCNN distilled from that export's RAFT-small FlowCNN
#            (configs/fast/train.sh: rounds 6-9 and four fine-tunes); configs/ship/flow_nets.sh makes
#            it models/flow.onnx, the default, and RAFT-small models/flow_raft.onnx (--flow-net raft).
#   Then: DepthCNN fine-tuned on street and layered scenes (configs/depth/train.sh, 3 street
#            scenes to 1 layered), exported into models/depth.onnx and models/weights.pt (no int8
#            twin: its error, 0.11 px, is above the exporter's bar).
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=PASSIVE
STEPS1A=${STEPS1A:-850}; STEPS1=${STEPS1:-300}; STEPS1L=${STEPS1L:-1000}
STEPS2=${STEPS2:-150}; STEPSV=${STEPSV:-4000}; STEPS1C=${STEPS1C:-2000}
STEPS4=${STEPS4:-3000}; STEPSP=${STEPSP:-6000}
R4=runs/r4_s2/last.ckpt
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
# round 3: the cost-volume DepthCNN from scratch (depth only), merged with round 2's networks
run 1 configs/ship/stage1_volume.toml runs/r3_vol   "$STEPSV"
[ -f runs/r3_merged.ckpt ] || effiscene ckpt merge runs/r3_merged.ckpt runs/r2_s2/last.ckpt depth=runs/r3_vol/last.ckpt
# FlowCNN: round 2's stage 1 resumed with its own optimizer state (--init would start a
# fresh Adam state, which sets a trained FlowCNN back), then RfM again on the new F^o
[ -d runs/r3_s1c ] || cp -r runs/r2_s1 runs/r3_s1c
effiscene train --stage 1 --data data/synth_train --out runs/r3_s1c --steps "$STEPS1C" --resume
[ -f runs/r3_merged2.ckpt ] || effiscene ckpt merge runs/r3_merged2.ckpt runs/r3_merged.ckpt flow=runs/r3_s1c/last.ckpt
run 2 configs/ship/stage2_vol.toml   runs/r3_s2b    "$STEPS2"  --init runs/r3_merged2.ckpt
# round 4: FlowCNN alone from round 3's FlowCNN, fresh Adam state with an lr warm-up
# (configs/ship/stage1_flow_r4.toml names models/weights.pt, the export of runs/r3_s2b:
# the same FlowCNN), then RfM again on the new F^o
run 1 configs/ship/stage1_flow_r4.toml runs/r4b_s1  "$STEPS4" --init runs/r3_s2b/last.ckpt
# the shipped FlowCNN is the mean of the last six checkpoints (steps 2,500-3,000)
[ -f runs/r4_avg.ckpt ] || effiscene ckpt average runs/r4_avg.ckpt flow \
  runs/r4b_s1/step_0002{5,6,7,8,9}00.ckpt runs/r4b_s1/last.ckpt
[ -f runs/r4_merged.ckpt ] || effiscene ckpt merge runs/r4_merged.ckpt runs/r3_s2b/last.ckpt flow=runs/r4_avg.ckpt
run 2 configs/ship/stage2_vol.toml   runs/r4_s2     "$STEPS2"  --init runs/r4_merged.ckpt
export_to_models() {  # calibration images from training data, never validation
  effiscene export --ckpt "$1" -o models/ --size 128x416 --int8 --calib-data data/synth_train
}
[ -f runs/r5_merged.ckpt ] || export_to_models "$R4"  # round 4's pipeline: PoseNet's teacher
# round 5: PoseNet alone (configs/pose/stage1_posenet.toml: its targets come from models/)
run 1 configs/pose/stage1_posenet.toml runs/posenet_corr "$STEPSP"
[ -f runs/r5_merged.ckpt ] || effiscene ckpt merge runs/r5_merged.ckpt "$R4" pose=runs/posenet_corr/last.ckpt
export_to_models runs/r5_merged.ckpt
bash configs/fast/train.sh
bash configs/ship/flow_nets.sh
# DepthCNN on street + layered scenes, from round 5's (models/weights.pt): its export replaces
# depth.onnx and weights.pt (the same RAFT-small, RfM and PoseNet) and drops the old int8 twin
[ -f runs/depth_mix3_merged.ckpt ] || bash configs/depth/train.sh 2000 480
[ -f runs/depth_export/depth.onnx ] || effiscene export --ckpt runs/depth_mix3_merged.ckpt -o runs/depth_export \
  --size 128x416 --int8 --calib-data data/synth_train
cp runs/depth_export/depth.onnx runs/depth_export/weights.pt models/
rm -f models/depth.int8.onnx
if [ -f runs/depth_export/depth.int8.onnx ]; then cp runs/depth_export/depth.int8.onnx models/; fi
