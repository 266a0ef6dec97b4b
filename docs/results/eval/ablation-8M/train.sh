#!/usr/bin/env bash
# The history ablation runs continued from 4M to 8M env steps (copies of abl-hH).
for h in 0 1 5 10; do
  /work/runs/roverfly-learner-abl --local --resume /work/runs/abl8-h$h --set total_env_steps=8000000 --quiet \
    > /work/runs/abl8-h$h.log 2>&1
done
