#!/usr/bin/env bash
# DepthCNN fine-tuned on street and layered scenes, resumably:
#   bash configs/depth/train.sh [STEPS [LAYERS [VARIANT]]]
# from models/weights.pt's DepthCNN, on the street training scenes and LAYERS layered ones
# (configs/depth/mix.sh; default 960), into RUN (a rerun resumes from its last.ckpt), STEPS total
# (default 2,000). At the end the mean of its last five checkpoints (configs/fast/mean_inputs.sh)
# is RUN_avg.ckpt, and RUN_merged.ckpt is models/weights.pt with that DepthCNN (effiscene ckpt
# merge), the checkpoint to export and measure (benchmarks/measure_depth.sh). The runs:
#   LAYERS 960: configs/depth/stage1_mix.toml, runs/depth_mix (2,000 steps, 30 min beside another run)
#   LAYERS 480: configs/depth/stage1_mix3.toml, runs/depth_mix3: three street scenes to one layered
# A third argument names a variant of the 480 run, tried and not kept (models/README.md, "Block-matcher
# candidates in the selection"):
#   bash configs/depth/train.sh 1500 480 lr     configs/depth/stage1_mix3_lr.toml, runs/depth_lr
#   bash configs/depth/train.sh 1500 480 guide  configs/depth/stage1_mix3_guide.toml, runs/depth_guide
#   bash configs/depth/train.sh 1500 480 occ    configs/depth/stage1_mix3_occ.toml, runs/depth_occ
#   bash configs/depth/train.sh 1500 480 slanted  configs/depth/stage1_mix3.toml on the 480 mix plus 480
#                                               photograph stereo scenes (--family slanted), runs/depth_slanted
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=PASSIVE
STEPS=${1:-2000}; LAYERS=${2:-960}; VARIANT=${3:-}
SLANTED=480  # the slanted variant's photograph stereo scenes
case $LAYERS/$VARIANT in
  960/) OUT=runs/depth_mix; CONFIG=configs/depth/stage1_mix.toml; DATA=data/synth_mix ;;
  480/) OUT=runs/depth_mix3; CONFIG=configs/depth/stage1_mix3.toml; DATA=data/synth_mix_480 ;;
  480/lr) OUT=runs/depth_lr; CONFIG=configs/depth/stage1_mix3_lr.toml; DATA=data/synth_mix_480 ;;
  480/guide) OUT=runs/depth_guide; CONFIG=configs/depth/stage1_mix3_guide.toml; DATA=data/synth_mix_480 ;;
  480/occ) OUT=runs/depth_occ; CONFIG=configs/depth/stage1_mix3_occ.toml; DATA=data/synth_mix_480 ;;
  480/slanted) OUT=runs/depth_slanted; CONFIG=configs/depth/stage1_mix3.toml; DATA=data/synth_mix_480_p$SLANTED ;;
  *) echo "error: LAYERS must be 960 (stage1_mix.toml) or 480 (stage1_mix3.toml; VARIANT lr, guide, occ or slanted), got $LAYERS $VARIANT" >&2; exit 2 ;;
esac
[ -d data/synth_train ] || effiscene synth data/synth_train -n 1500 --seed 1 --size 256x832
[ -d data/synth_layers_train ] || effiscene synth data/synth_layers_train -n 1000 --seed 2 --size 256x832 --family layers
if [ "$VARIANT" = slanted ]; then
  [ -d data/slanted_train ] || effiscene synth data/slanted_train -n "$SLANTED" --seed 11 --size 256x832 --family slanted --workers 2
  bash configs/depth/mix.sh "$LAYERS" "$SLANTED"
else
  bash configs/depth/mix.sh "$LAYERS"
fi
if [ -f "$OUT/last.ckpt" ]; then
  effiscene train --stage 1 --data "$DATA" --out "$OUT" --steps "$STEPS" --resume
else
  effiscene train --stage 1 --data "$DATA" --config "$CONFIG" --init models/weights.pt --out "$OUT" --steps "$STEPS"
fi
mapfile -t LAST5 < <(bash configs/fast/mean_inputs.sh "$OUT" "$STEPS")
[ ${#LAST5[@]} -eq 5 ] || exit 2
effiscene ckpt average "${OUT}_avg.ckpt" depth "${LAST5[@]}"
effiscene ckpt merge "${OUT}_merged.ckpt" models/weights.pt depth="${OUT}_avg.ckpt"
