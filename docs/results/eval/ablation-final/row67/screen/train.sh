#!/usr/bin/env bash
# The screen that led to row 67 (2026-12-25): backplay staged by hand, in two legs per run.
# Leg 1 trains row 62's recipe with backplay all but off (backplay_fraction 1e-12, the
# smallest the configuration takes) and a constant learning rate to 4 M env steps; leg 2
# resumes it to 8 M with the recipe's backplay (0.8) and linear rate (at 4 M the linear
# schedule over 8 M is at half of ppo.lr, where row 62 is there too). H = 10 at seeds 1 and 2,
# H = 1 at seed 1, three at a time, ppo.threads=1. Row 67 itself trains in one leg with
# env.training.backplay_after_updates (the option this screen asked for).
set -euo pipefail
cd "$(dirname "$0")/../../../../../.."
ABL_CONFIG=docs/results/study/screening/s-bpN-s1/config.toml
ABL_RUNS=runs/stage
. docs/results/eval/ablation-final/lib.sh
S=${S:-4000000}
one() {
  local name=$1 seed=$2 h=$3
  shift 3
  train "$name" "$seed" "$h" "$@" --set env.training.backplay_fraction=1e-12 \
    --set ppo.lr_schedule=constant --set total_env_steps="$S"
  "$bin/roverfly-learner" --local --resume "$ABL_RUNS/$name" --set total_env_steps=8000000 \
    --set ppo.lr_schedule=linear --set env.training.backplay_fraction=0.8 --quiet \
    > "$ABL_RUNS/$name.leg2.log" 2>&1
}
one st-h10-s1 1 10 "${h10[@]}" & one st-h10-s2 2 10 "${h10[@]}" & one st-h1-s1 1 1 & wait
