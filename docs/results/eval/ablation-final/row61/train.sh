#!/usr/bin/env bash
# The history ablation at row 61 of the accuracy study (configs/default.toml on 2026-12-25
# until row 62): 8 M env steps per run, two runs at a time with ppo.threads=1 on the 2-core
# Zen 5 VM (bf16). H = 1 is row 61 itself: the study's row 61 runs at training seeds 1
# and 2 (docs/results/study/screening/s-bpM-s1, -s2).
#
# H = 0 takes the committed rows cut to its history, H = 5 reads them whole (the learner does
# both). H = 10 reads the three files replayed at history 10 (../default/demos/ and
# ../row38/demos/), which cut back to H = 5 are the default's rows to the bit
# (../row38/check_cut.py).
# The recipe is read from docs/results/study/screening/s-bpM-s1/config.toml
# (the configuration that run wrote), not from
# configs/default.toml, which has moved on since; only the run name, seed, update threads,
# history and the options below are set on top.
set -euo pipefail
cd "$(dirname "$0")/../../../../.."
ABL_CONFIG=docs/results/study/screening/s-bpM-s1/config.toml
ABL_RUNS=runs/ablation61
. docs/results/eval/ablation-final/lib.sh   # train, h10
if [ "${1:-}" = long ]; then
  # H = 10 at twice the env steps (seed 1; 886 s beside other runs): does it learn later,
  # or not at all? (h10long/)
  train h10long-s1 1 10 "${h10[@]}" --set total_env_steps=16000000
  exit
fi
train h0-s1 1 0 & train h5-s1 1 5 & wait
train h10-s1 1 10 "${h10[@]}" & train h0-s2 2 0 & wait
train h5-s2 2 5 & train h10-s2 2 10 "${h10[@]}" & wait
