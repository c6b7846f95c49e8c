#!/usr/bin/env bash
# Every figure of models/README.md, in one run (torch-free except the bench's torch rows):
#   held-aside synthetic validation (data/synth_val: seed 9001, never trained on) for the
#   shipped ONNX models (at their default working size, and forced to 256x832) and the OpenCV
#   classical pipeline, the Middlebury motorcycle check, and the complexity table.
#   Writes runs/validate/*.json.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=runs/validate; mkdir -p "$OUT"
VAL=${VAL:-data/synth_val}
[ -d "$VAL" ] || effiscene synth "$VAL" -n 40 --seed 9001 --size 256x832
effiscene eval kitti2015 "$VAL" --json "$OUT/eval_effiscene.json"
rm -rf "$OUT/pred_256" && effiscene infer --kitti "$VAL" -o "$OUT/pred_256" --size 256x832 >/dev/null
effiscene eval kitti2015 "$VAL" --pred "$OUT/pred_256" --json "$OUT/eval_effiscene_256x832.json"
if ls models/*.int8.onnx >/dev/null 2>&1; then
  rm -rf "$OUT/pred_int8" && effiscene infer --kitti "$VAL" -o "$OUT/pred_int8" --int8 >/dev/null
  effiscene eval kitti2015 "$VAL" --pred "$OUT/pred_int8" --json "$OUT/eval_effiscene_int8.json"
fi
rm -rf "$OUT/pred_classical" && effiscene infer --kitti "$VAL" -o "$OUT/pred_classical" --classical >/dev/null
effiscene eval kitti2015 "$VAL" --pred "$OUT/pred_classical" --json "$OUT/eval_classical.json"
python benchmarks/real_motorcycle.py --json "$OUT/motorcycle.json"
effiscene bench --fps --runs "${RUNS:-10}" --json "$OUT/bench.json"
