#!/usr/bin/env bash
# The history ablation at row 62 of the accuracy study (configs/default.toml on 2026-12-25
# until row 67): 8 M env steps per run, three runs at a time with ppo.threads=1 on the 2-core
# Zen 5 VM (bf16). H = 1 is row 62 itself: the study's row 62 runs at training seeds 1 and 2
# (docs/results/study/screening/s-bpN-s1, -s2).
#
# H = 0 takes the committed rows cut to its history, H = 5 reads them whole (the learner does
# both). H = 10 reads the three files replayed at history 10 (../default/demos/ and
# ../row38/demos/), which cut back to H = 5 are the default's rows to the bit
# (../row38/check_cut.py).
# The recipe is read from docs/results/study/screening/s-bpN-s1/config.toml
# (the configuration that run wrote), not from configs/default.toml, so that it stays row 62's
# when the default moves on; only the run name, seed, update threads, history and the options
# below are set on top.
set -euo pipefail
cd "$(dirname "$0")/../../../../.."
ABL_CONFIG=docs/results/study/screening/s-bpN-s1/config.toml
ABL_RUNS=runs/ablation62
. docs/results/eval/ablation-final/lib.sh   # train, h10
if [ "${1:-}" = long ]; then
  # H = 10 at twice the env steps (seeds 1 and 2, side by side): against row 64, which is
  # H = 1 at 16 M env steps (docs/results/study/screening/s-bpN16-s1, -s2). (h10long/)
  train h10long-s1 1 10 "${h10[@]}" --set total_env_steps=16000000 &
  train h10long-s2 2 10 "${h10[@]}" --set total_env_steps=16000000 & wait
  exit
fi
if [ "${1:-}" = longer ]; then
  # Neither H = 10 run tracked by 16 M env steps: both continued to 24 M (the linear rate
  # follows the new total, restarting at a third of ppo.lr). (h10long/)
  for s in 1 2; do
    "$bin/roverfly-learner" --local --resume "$ABL_RUNS/h10long-s$s" --set total_env_steps=24000000 \
      --quiet > "$ABL_RUNS/h10long-s$s.24m.log" 2>&1 &
  done
  wait
  exit
fi
train h0-s1 1 0 & train h5-s1 1 5 & train h10-s1 1 10 "${h10[@]}" & wait
train h0-s2 2 0 & train h5-s2 2 5 & train h10-s2 2 10 "${h10[@]}" & wait
