#!/usr/bin/env bash
# The study's whole set of evaluations of one run (its latest checkpoint), one thread each:
# the protocol at the evaluator's seed (eval-last/), tracking and hover at three more seeds
# (seeds/seed*/), 64 episodes per condition (th64/), the grid at 16 per cell (grid16/) and the
# 1 000 held-out tracking starts per condition, 4 s each (HELDOUT, default RUN/heldout).
#
#   docs/results/study/evaluate.sh RUN [HELDOUT]
set -euo pipefail
cd "$(dirname "$0")/../../.."
run=$1
held=${2:-$run/heldout}
eval=${BIN:-target/release}/roverfly-eval
"$eval" run "$run" --episodes 16 --threads 1 --quiet --out "$run/eval-last"
for s in 9100003 9200007 9300001; do
  "$eval" run "$run" --suites tracking,hover --episodes 16 --seed "$s" --threads 1 --quiet \
    --out "$run/seeds/seed$s"
done
"$eval" run "$run" --suites tracking,hover --episodes 64 --seed 9500003 --threads 1 --quiet \
  --out "$run/th64"
"$eval" run "$run" --suites grid --grid-episodes 16 --seed 9400001 --threads 1 --quiet \
  --out "$run/grid16"
"$eval" run "$run" --suites tracking --episodes 1000 --tracking-seconds 4 --seed 7300001 \
  --threads 1 --quiet --out "$held"
