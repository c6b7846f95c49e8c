#!/usr/bin/env bash
# The FastFlowCNN training rounds (issue 13). Resumes: rerun after an interruption and it
# continues from runs/fast_r1/last.ckpt. STEPS sets the run's total steps.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=PASSIVE
STEPS=${STEPS:-6000}
[ -d data/synth_train ] || effiscene synth data/synth_train -n 1500 --seed 1 --size 256x832
if [ -f runs/fast_r1/last.ckpt ]; then
  effiscene train --stage 1 --data data/synth_train --out runs/fast_r1 --steps "$STEPS" --resume
else
  effiscene train --stage 1 --data data/synth_train --config configs/fast/stage1_r1.toml --out runs/fast_r1 --steps "$STEPS"
fi
