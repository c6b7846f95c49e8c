#!/usr/bin/env bash
# Every figure of a DepthCNN candidate beside the shipped one and OpenCV's SGBM, in one run:
#   bash benchmarks/measure_depth.sh CKPT OUT
# CKPT: a checkpoint with the candidate DepthCNN (e.g. runs/depth_mix_merged.ckpt from
# configs/depth/train.sh). OUT/models is models/ with the candidate's depth.onnx and, where the
# exporter's check passes, its int8 twin (exported as configs/ship/train.sh exports, 128x416).
# A rerun reuses OUT/export. Written to OUT/:
#   eval_{models,cand,classical}_{tune_streets,tune_layers}.json   the tuning splits (pick here)
#   eval_{models,cand,classical}_{synth_val,synth_layers_val}.json the validation scenes (report)
#   real_checks_{models,cand}.json   real photographs: layered stereo (tune and reserved val) + flow
#   motorcycle_{models,cand}.json    Middlebury motorcycle (reserved: report only)
# The tuning folders come from configs/depth/mix.sh; data/synth_layers_val from
#   effiscene synth data/synth_layers_val -n 40 --seed 9002 --size 256x832 --family layers
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -eq 2 ] || { echo "usage: $0 CKPT OUT" >&2; exit 2; }
CKPT=$1; OUT=$2
[ -f "$CKPT" ] || { echo "error: $CKPT: no such file" >&2; exit 2; }
bash configs/depth/mix.sh >/dev/null
[ -d data/synth_val ] || effiscene synth data/synth_val -n 40 --seed 9001 --size 256x832
[ -d data/synth_layers_val ] || effiscene synth data/synth_layers_val -n 40 --seed 9002 --size 256x832 --family layers
mkdir -p "$OUT"
[ -f "$OUT/export/depth.onnx" ] || effiscene export --ckpt "$CKPT" -o "$OUT/export" --size 128x416 --int8 \
  --calib-data data/synth_train --json "$OUT/export.json"
rm -rf "$OUT/models"; mkdir -p "$OUT/models"
cp models/*.onnx "$OUT/models/"
cp "$OUT/export/depth.onnx" "$OUT/models/"
rm -f "$OUT/models/depth.int8.onnx"  # the shipped twin is not the candidate's: the exporter's own, if it wrote one
if [ -f "$OUT/export/depth.int8.onnx" ]; then cp "$OUT/export/depth.int8.onnx" "$OUT/models/"; fi
for V in tune_streets tune_layers synth_val synth_layers_val; do
  effiscene eval kitti2015 "data/$V" --models models --json "$OUT/eval_models_$V.json" > /dev/null
  effiscene eval kitti2015 "data/$V" --models "$OUT/models" --json "$OUT/eval_cand_$V.json" > /dev/null
  effiscene eval kitti2015 "data/$V" --classical --json "$OUT/eval_classical_$V.json" > /dev/null
done
python benchmarks/real_checks.py --models models --split tune --split val --stereo --json "$OUT/real_checks_models.json" > "$OUT/real_checks_models.txt"
python benchmarks/real_checks.py --models "$OUT/models" --split tune --split val --stereo --json "$OUT/real_checks_cand.json" > "$OUT/real_checks_cand.txt"
python benchmarks/real_motorcycle.py --models models --json "$OUT/motorcycle_models.json" > /dev/null
python benchmarks/real_motorcycle.py --models "$OUT/models" --json "$OUT/motorcycle_cand.json" > /dev/null
python - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
print("| scenes | pipeline | AbsRel | D1-all % | fused F EPE | mean IoU | pose ° / % |")
print("|---|---|---|---|---|---|---|")
for v in ("tune_streets", "tune_layers", "synth_val", "synth_layers_val"):
    for who in ("models", "cand", "classical"):
        d = json.loads((out / f"eval_{who}_{v}.json").read_text())
        print(f"| {v} | {who} | {d['depth']['abs_rel']:.3f} | {d['depth']['d1_all']:.2f} | {d['flow']['epe_all']:.2f} | "
              f"{d['seg']['mean_iou']:.3f} | {d['pose']['rot_err_deg']:.4f} / {100 * d['pose']['trans_err_rel']:.2f} |")
PY
