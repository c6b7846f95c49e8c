#!/usr/bin/env bash
# Accuracy figures of one FastFlowCNN candidate beside the shipped RAFT-small FlowCNN, in one run
# (the tables of models/README.md's FastFlowCNN section):
#   bash benchmarks/measure_fast.sh CKPT OUT
# CKPT: a checkpoint whose model.flow_kind is "fast" (e.g. runs/fast_w7_avg.ckpt); OUT: a folder.
# WITH_RAFT=1 also probes the shipped RAFT-small FlowCNN (models/weights.pt) on the same pairs and
# runs the real checks with it (models/flow_raft.onnx: OUT/real_checks_raft.json, real_checks_raft.txt).
#   OUT/probe_*.txt    F^o Fl-all / EPE on the tuning split (scenes 1460-1499 of data/synth_train,
#                      held aside by the trainer) at 128x416, 160x512, 192x624 and 256x832,
#                      with 3 and 6 refinements, where the outliers fall (at 128x416), and the
#                      invented motion on textureless pairs (at 192x624 and 256x832)
#   OUT/probe_still.md the motion it invents on still pairs drawn as training draws them
#                      (benchmarks/probe_still.py, at 192x624 and 256x832): the tuning-side probe
#                      for the textureless bar
#   OUT/models/        the candidate exported beside the shipped DepthCNN and RfM (fp32 and int8)
#   OUT/real_checks.json, real_checks.txt
#                      the real-photograph known-motion checks (tune and val splits, DIS and zero
#                      flow in the same run) at the default working size and at 256x832
#   OUT/motorcycle.json  the Middlebury motorcycle pair (SGBM / DIS in the same run)
#   OUT/eval.json      the held-aside synthetic validation (data/synth_val) of the pipeline with it
#   OUT/models_it6/, OUT/eval_it6_{160x512,192x624,256x832}.json
#                      the same validation with the candidate exported with 6 refinements, run at
#                      160x512, 192x624 and 256x832 (DepthCNN at 128x416): where it scores best
#   OUT/real_checks_it6.json, real_checks_it6.txt, motorcycle_it6.json
#                      the real checks (at its declared working size 192x624 and at 256x832) and the
#                      motorcycle pair of that export (DepthCNN at its own 128x416): what the
#                      runtime ran as the default flow.onnx until 2026-12-24 (now the 4-refinement
#                      export; the real checks apply the pipeline's variational refinement of F^o
#                      to every export here, as the runtime does)
#   OUT/models_it3/, OUT/real_checks_it3.*, OUT/eval_it3_256x832.json
#                      the candidate with 3 refinements, declared at 256x832 (the paper's size)
# No timing here: run `effiscene bench --fps --flow-models OUT/models ...` on an idle machine.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -eq 2 ] || { echo "usage: $0 CKPT OUT" >&2; exit 2; }
CKPT=$1; OUT=$2
[ -f "$CKPT" ] || { echo "error: $CKPT: no such file" >&2; exit 2; }
mkdir -p "$OUT"
TRAIN=${TRAIN:-data/synth_train}; VAL=${VAL:-data/synth_val}
to() {  # to FILE COMMAND...: COMMAND's stdout into FILE, which appears only once COMMAND succeeds
  local file=$1; shift
  "$@" > "$file.part" && mv "$file.part" "$file"
}
probe() {  # probe NAME CKPT OPTIONS...: the tuning-split table into OUT/probe_NAME.txt
  local name=$1 ckpt=$2; shift 2
  to "$OUT/probe_$name.txt" python benchmarks/probe_flow_fl.py "$ckpt" "$TRAIN" --start 1460 --stop 1500 "$@"
}
probe 128x416 "$CKPT" --iters 3 6 --regions
probe 160x512 "$CKPT" --size 160x512 --iters 3 6
probe 192x624 "$CKPT" --size 192x624 --iters 3 6 --textureless
probe 256x832 "$CKPT" --size 256x832 --iters 3 6 --textureless
to "$OUT/probe_still.md" python benchmarks/probe_still.py "$CKPT" --size 192x624 --size 256x832
if [ -n "${WITH_RAFT:-}" ]; then  # the shipped RAFT-small (8 refinements) on the same pairs
  probe raft_128x416 models/weights.pt --regions
  probe raft_256x832 models/weights.pt --size 256x832
fi
python benchmarks/make_fast_models.py "$OUT/models" --ckpt "$CKPT" --int8 --calib-data "$TRAIN"
to "$OUT/real_checks.txt" python benchmarks/real_checks.py --models "$OUT/models" --split tune --split val \
  --size default --size 256x832 --json "$OUT/real_checks.json"
python benchmarks/real_motorcycle.py --models "$OUT/models" --json "$OUT/motorcycle.json"
[ -d "$VAL" ] || effiscene synth "$VAL" -n 40 --seed 9001 --size 256x832
effiscene eval kitti2015 "$VAL" --models "$OUT/models" -o "$OUT/eval_pred" --overwrite --json "$OUT/eval.json"
python benchmarks/make_fast_models.py "$OUT/models_it6" --ckpt "$CKPT" --flow-iters 6 --working-size 192x624
to "$OUT/real_checks_it6.txt" python benchmarks/real_checks.py --models "$OUT/models_it6" --split tune --split val \
  --size default --size 256x832 --json "$OUT/real_checks_it6.json"
python benchmarks/real_motorcycle.py --models "$OUT/models_it6" --json "$OUT/motorcycle_it6.json"
for size in 160x512 192x624 256x832; do
  effiscene eval kitti2015 "$VAL" --models "$OUT/models_it6" --size "$size" --depth-size 128x416 \
    -o "$OUT/eval_pred_it6_$size" --overwrite --json "$OUT/eval_it6_$size.json"
done
python benchmarks/make_fast_models.py "$OUT/models_it3" --ckpt "$CKPT" --flow-iters 3 --working-size 256x832
to "$OUT/real_checks_it3.txt" python benchmarks/real_checks.py --models "$OUT/models_it3" --split tune --split val \
  --size default --json "$OUT/real_checks_it3.json"
effiscene eval kitti2015 "$VAL" --models "$OUT/models_it3" --size 256x832 --depth-size 128x416 \
  -o "$OUT/eval_pred_it3_256x832" --overwrite --json "$OUT/eval_it3_256x832.json"
if [ -n "${WITH_RAFT:-}" ]; then  # the shipped RAFT-small at its own size, on the same real pairs
  to "$OUT/real_checks_raft.txt" python benchmarks/real_checks.py --models models --flow-net raft --split tune \
    --split val --size default --json "$OUT/real_checks_raft.json"
fi
