#!/usr/bin/env bash
# Evaluates the history ablation at row 62 (train.sh): for each training seed, the four
# policies (H = 0, 1, 5, 10, each at its last checkpoint) fly the same 32 unseen tracking
# references at each end of the payload domain (seed 9000001), and each H = 0/5/10 policy flies
# the study's 1 000 held-out starts per condition (seed 7300001, 4 s). H = 1 is row 62 itself,
# whose held-out figures are the study's (docs/results/study/demos/heldout-seed7300001/bpN-s*).
# Usage: evaluate.sh SEED...   (training seeds whose four runs are finished; default: 1 2)
set -euo pipefail
cd "$(dirname "$0")/../../../../.."
bin=${BIN:-target/release}
here=docs/results/eval/ablation-final/row62
runs=${RUNS:-runs/ablation62}
seeds=("$@")
[ ${#seeds[@]} -gt 0 ] || seeds=(1 2)
for s in "${seeds[@]}"; do
  "$bin/roverfly-eval" ablation "$runs/h0-s$s" "docs/results/study/screening/s-bpN-s$s" \
    "$runs/h5-s$s" "$runs/h10-s$s" \
    --episodes 32 --threads "${THREADS:-1}" --quiet --out "$here/seed$s"
  for h in 0 5 10; do
    "$bin/roverfly-eval" run "$runs/h$h-s$s" --suites tracking --episodes 1000 \
      --tracking-seconds 4 --seed 7300001 --threads "${THREADS:-1}" --quiet \
      --out "$here/heldout/h$h-s$s"
  done
done
# What is committed: the reports and summaries, and every episode gzipped.
find "$here/seed"* "$here/heldout" -name episodes.csv -exec gzip -f {} + 2>/dev/null || true
find "$here/seed"* "$here/heldout" \( -name results.json -o -name '*.png' \) -delete 2>/dev/null || true
