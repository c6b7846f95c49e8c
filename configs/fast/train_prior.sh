#!/usr/bin/env bash
# The FastFlowCNN fine-tuned with its match's zero-motion prior (configs/fast/finetune.sh has the details):
# runs/fast_prior, its mean runs/fast_prior_avg.ckpt. STEPS (default 1,500) as in finetune.sh.
exec bash "$(dirname "$0")/finetune.sh" configs/fast/stage1_prior.toml runs/fast_prior "${STEPS:-1500}"
