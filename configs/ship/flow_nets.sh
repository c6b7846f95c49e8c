#!/usr/bin/env bash
# The two FlowCNNs of models/, from their checkpoints (the last step of configs/ship/train.sh):
#   models/flow.onnx         the default: the FastFlowCNN, runs/fast_still_avg.ckpt (configs/fast/train.sh)
#                            kept as models/fast_flow.pt, exported with 4 refinements (6 until
#                            2026-12-24, when the pipeline's variational refinement of F^o took the
#                            time of the two it dropped; models/README.md) and its declared
#                            working size 192x624 (no int8 twin: its error is above the exporter's bar)
#   models/flow_raft.onnx    the paper's RAFT-small FlowCNN of models/weights.pt (--flow-net raft)
#   models/flow_raft.int8.onnx   and its int8 twin: the flow.onnx and flow.int8.onnx that the round-5
#                            export of configs/ship/train.sh has just written, renamed; without them
#                            (a folder whose flow.onnx is already the FastFlowCNN) exported again
#                            from models/weights.pt (fp32 equal to 3.4e-5 px; the int8 twin's
#                            calibration is not bit-reproducible: 0.098 px from fp32 on a rerun of
#                            2026-12-22 against the shipped twin's 0.065)
# models/weights.pt (RAFT-small, DepthCNN, RfM, PoseNet) stays: it is the teacher of the FastFlowCNN's
# configs and the source of DepthCNN, RfM and PoseNet. Both exports touch only their own files.
set -euo pipefail
cd "$(dirname "$0")/../.."
FAST=${FAST:-runs/fast_still_avg.ckpt}
[ -f "$FAST" ] || { echo "error: $FAST: no such file (bash configs/fast/train.sh)" >&2; exit 2; }
[ "$(realpath "$FAST")" = "$(realpath models/fast_flow.pt)" ] || cp "$FAST" models/fast_flow.pt
name=$(python -c "from effiscene.export.metadata import read_metadata; print(read_metadata('models/flow.onnx')['effiscene.name'])")
if [[ $name == FlowCNN* ]]; then  # the RAFT-small export of configs/ship/train.sh
  mv models/flow.onnx models/flow_raft.onnx
  if [ -f models/flow.int8.onnx ]; then mv models/flow.int8.onnx models/flow_raft.int8.onnx; fi
elif [ ! -f models/flow_raft.onnx ]; then
  effiscene export --ckpt models/weights.pt -o models --flow-net raft --size 128x416 --int8 --calib-data data/synth_train
fi
effiscene export --ckpt models/fast_flow.pt -o models --flow-only --flow-iters 4 --working-size 192x624
