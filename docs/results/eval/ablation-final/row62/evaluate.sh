#!/usr/bin/env bash
# Evaluates the history ablation at row 62 (train.sh): for each training seed, the four
# policies (H = 0, 1, 5, 10, each at its last checkpoint) fly the same 32 unseen tracking
# references at each end of the payload domain (seed 9000001), and each H = 0/5/10 policy flies
# the study's 1 000 held-out starts per condition (seed 7300001, 4 s). H = 1 is row 62 itself,
# whose held-out figures are the study's (docs/results/study/demos/heldout-seed7300001/bpN-s*).
# Usage: evaluate.sh SEED...   (training seeds whose four runs are finished; default: 1 2)
set -euo pipefail
cd "$(dirname "$0")/../../../../.."
ABL_CONFIG=docs/results/study/screening/s-bpN-s1/config.toml
ABL_RUNS=runs/ablation62
. docs/results/eval/ablation-final/lib.sh
if [ "${1:-}" = long ]; then
  # H = 10 at 8, 16 and 24 M env steps (train.sh, then train.sh long and longer; the 16 M
  # checkpoints kept as h10long16-s*) beside H = 1 at 16 M (row 64), per training seed, and the
  # 24 M policies on the held-out starts. RUNS overrides where the runs are read from.
  runs=${RUNS:-$ABL_RUNS}
  here=docs/results/eval/ablation-final/row62
  for s in 1 2; do
    "$bin/roverfly-eval" ablation "$runs/h10-s$s" "$runs/h10long16-s$s" "$runs/h10long-s$s" \
      docs/results/study/screening/s-bpN16-s$s --episodes 32 --threads "${THREADS:-1}" --quiet \
      --out "$here/h10long/seed$s"
    "$bin/roverfly-eval" run "$runs/h10long-s$s" --suites tracking --episodes 1000 \
      --tracking-seconds 4 --seed 7300001 --threads "${THREADS:-1}" --quiet \
      --out "$here/heldout/h10long-s$s"
  done
  tidy "$here/h10long" "$here/heldout"
  exit
fi
evaluate docs/results/eval/ablation-final/row62 "" 1 docs/results/study/screening/s-bpN-s%s "$@"
