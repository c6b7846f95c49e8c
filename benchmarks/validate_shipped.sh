#!/usr/bin/env bash
# Every figure of models/README.md, in one run (torch-free except the bench's torch rows):
#   held-aside synthetic validation (data/synth_val: seed 9001, never trained on) for the
#   shipped ONNX models (at their default working size, with and without the RfM
#   motion-evidence rule, and forced to 256x832) and the OpenCV classical pipeline (with
#   and without the rule), the Middlebury motorcycle check, and the complexity table
#   (networks at 256x832, and at the models' working size for a 256x832 input).
#   Writes runs/validate/*.json.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=runs/validate; mkdir -p "$OUT"
VAL=${VAL:-data/synth_val}
[ -d "$VAL" ] || effiscene synth "$VAL" -n 40 --seed 9001 --size 256x832
score() {  # score NAME PIPELINE_OPTIONS...: eval predicts with infer's options, scores into OUT/eval_NAME.json
  local name=$1; shift
  effiscene eval kitti2015 "$VAL" --json "$OUT/eval_$name.json" "$@"
}
score effiscene
score effiscene_paper_rfm --no-rfm-evidence
score effiscene_256x832 --size 256x832
# the int8 row only where the default pipeline has a twin to run (flow_raft's and pose's are not its)
rm -f "$OUT/eval_effiscene_int8.json"
if [ -f models/flow.int8.onnx ] || [ -f models/depth.int8.onnx ]; then score effiscene_int8 --int8; fi
score classical --classical
score classical_paper_rfm --classical --no-rfm-evidence
python benchmarks/real_motorcycle.py --json "$OUT/motorcycle.json"
effiscene bench --fps --runs "${RUNS:-10}" --json "$OUT/bench.json"
effiscene bench --fps --runs "${RUNS:-10}" --working-size model --no-torch --json "$OUT/bench_model.json"
