#!/usr/bin/env bash
# The history ablation at the default recipe of its day (configs/ppo.toml, 8 M env steps):
# one training run per H and training seed, two at a time with ppo.threads=1 (H = 5 is the recipe
# itself: docs/results/study/final-s1 and final-s2), then one ablation table per seed.
set -euo pipefail
cd "$(dirname "$0")/../../../.."
for seed in 1 2; do
  for h in 0 1 10; do
    CONFIG=configs/ppo.toml docs/results/study/run.sh a-h$h-s$seed 8000000 \
      --set ppo.threads=1 --set env.observation.history=$h --set seed=$seed &
    [ "$(jobs -r | wc -l)" -ge 2 ] && wait -n
  done
done
wait
for seed in 1 2; do
  target/release/roverfly-eval ablation runs/study/a-h0-s$seed runs/study/a-h1-s$seed \
    docs/results/study/final-s$seed/run runs/study/a-h10-s$seed --best --episodes 32 \
    --out docs/results/eval/ablation-final/seed$seed --quiet
done
