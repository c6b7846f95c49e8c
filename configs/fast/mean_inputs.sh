#!/usr/bin/env bash
# mean_inputs.sh RUN_DIR STEPS: the five checkpoints whose mean is a FastFlowCNN round's candidate,
# steps STEPS-1000 to STEPS, one path per line (used by configs/fast/train.sh).
# The trainer writes step_NNNNNNN.ckpt every ckpt_every (250) steps but not at the last step, which
# only last.ckpt holds; so the five are the last four step files before STEPS and last.ckpt. A step
# file at STEPS itself (a run stopped there by hand) holds the same state as last.ckpt and is left
# out. Exits 2 with a one-line error if RUN_DIR lacks last.ckpt or four earlier step files.
set -euo pipefail
[ $# -eq 2 ] || { echo "usage: $0 RUN_DIR STEPS" >&2; exit 2; }
dir=$1; steps=$2
[ -f "$dir/last.ckpt" ] || { echo "error: $dir: no last.ckpt" >&2; exit 2; }
mapfile -t before < <(ls "$dir" | grep -E '^step_[0-9]{7}\.ckpt$' | sort \
  | awk -v s="$steps" '{ n = substr($0, 6, 7) + 0; if (n < s) print }' | tail -4)
[ ${#before[@]} -eq 4 ] || { echo "error: $dir: ${#before[@]} step files before step $steps, need 4" >&2; exit 2; }
printf '%s\n' "${before[@]/#/$dir/}" "$dir/last.ckpt"
