#!/usr/bin/env bash
# Evaluates the history ablation at row 67 (train.sh): for each training seed, the four
# policies (H = 0, 1, 5, 10, each at its last checkpoint) fly the same 32 unseen tracking
# references at each end of the payload domain (seed 9000001), and each H = 0/5/10 policy flies
# the study's 1 000 held-out starts per condition (seed 7300001, 4 s). H = 1 is row 67 itself,
# whose held-out figures are the study's (docs/results/study/demos/heldout-seed7300001/bpL-s*).
# RUNS overrides where the runs are read from (default runs/ablation67; the committed runs are
# in runs/ here).
# Usage: evaluate.sh SEED...   (training seeds whose four runs are finished; default: 1 2)
set -euo pipefail
cd "$(dirname "$0")/../../../../.."
ABL_CONFIG=docs/results/study/screening/s-bpL-s1/config.toml
ABL_RUNS=runs/ablation67
. docs/results/eval/ablation-final/lib.sh
evaluate docs/results/eval/ablation-final/row67 "" 1 docs/results/study/screening/s-bpL-s%s "$@"
