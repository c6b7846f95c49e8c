#!/usr/bin/env bash
# Every figure of models/README.md, in one run (torch-free except the bench's torch rows):
#   held-aside synthetic validation (data/synth_val: seed 9001, never trained on) for the
#   shipped ONNX models and the OpenCV classical pipeline, the Middlebury motorcycle check,
#   and the complexity table. Writes runs/validate/*.json.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=runs/validate; mkdir -p "$OUT"
VAL=${VAL:-data/synth_val}
[ -d "$VAL" ] || effiscene synth "$VAL" -n 40 --seed 9001 --size 256x832
effiscene eval kitti2015 "$VAL" --json "$OUT/eval_effiscene.json"
rm -rf "$OUT/pred_int8" && effiscene infer --kitti "$VAL" -o "$OUT/pred_int8" --int8 >/dev/null
effiscene eval kitti2015 "$VAL" --pred "$OUT/pred_int8" --json "$OUT/eval_effiscene_int8.json"
rm -rf "$OUT/pred_classical" && effiscene infer --kitti "$VAL" -o "$OUT/pred_classical" --classical >/dev/null
effiscene eval kitti2015 "$VAL" --pred "$OUT/pred_classical" --json "$OUT/eval_classical.json"
python benchmarks/real_motorcycle.py --json "$OUT/motorcycle.json"
effiscene bench --fps --runs ${RUNS:-10} --json "$OUT/bench.json"
