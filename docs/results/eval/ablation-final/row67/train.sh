#!/usr/bin/env bash
# The history ablation at row 67 of the accuracy study (configs/default.toml since
# 2026-12-25, final): row 62 with backplay from learner update 1 000 on
# (env.training.backplay_after_updates, 4.1 M env steps). 8 M env steps per run, three runs at
# a time with ppo.threads=1 on the 2-core Zen 5 VM (bf16). H = 1 is the default itself: the
# study's row 67 runs at training seeds 1 and 2 (docs/results/study/screening/s-bpL-s1, -s2).
#
# H = 0 takes the committed rows cut to its history, H = 5 reads them whole (the learner does
# both). H = 10 reads the three files replayed at history 10 (../default/demos/ and
# ../row38/demos/), which cut back to H = 5 are the default's rows to the bit
# (../row38/check_cut.py). The recipe is read from the configuration row 67's seed-1 run wrote
# (docs/results/study/screening/s-bpL-s1/config.toml), so that it stays row 67's when the
# default moves on; only the run name, seed, update threads and history (and H = 10's
# demonstration files) are set on top.
set -euo pipefail
cd "$(dirname "$0")/../../../../.."
ABL_CONFIG=${ABL_CONFIG:-docs/results/study/screening/s-bpL-s1/config.toml}
ABL_RUNS=runs/ablation67
. docs/results/eval/ablation-final/lib.sh   # train, h10
train h0-s1 1 0 & train h5-s1 1 5 & train h10-s1 1 10 "${h10[@]}" & wait
train h0-s2 2 0 & train h5-s2 2 5 & train h10-s2 2 10 "${h10[@]}" & wait
