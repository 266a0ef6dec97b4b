#!/usr/bin/env bash
# The history ablation at row 41 of the accuracy study (configs/default.toml since
# 2026-12-24): 8 M env steps per run, two runs at a time with ppo.threads=1 on the 2-core VM.
# H = 5 is the default itself: the study's row 41 runs at training seeds 1 and 2
# (docs/results/study/screening/s-smooth39-s1, -s2).
#
# H = 0 and 1 take the committed rows cut to their history (the learner does it). H = 10 reads
# the three files replayed at history 10 (../default/demos/ and ../row38/demos/), which cut
# back to H = 5 are the default's rows to the bit (../row38/check_cut.py).
# The runs of 2026-12-24 were trained from configs/default.toml of the day with row 41's two
# reward scales on the command line (--set env.reward.scales.action_rate=1.0 --set
# env.reward.scales.body_rate=0.5); their config.toml is what this script writes.
# The recipe is read from docs/results/study/screening/s-smooth39-s1/config.toml
# (the configuration that run wrote), not from
# configs/default.toml, which has moved on since; only the run name, seed, update threads,
# history and the options below are set on top.
set -euo pipefail
cd "$(dirname "$0")/../../../../.."
ABL_CONFIG=docs/results/study/screening/s-smooth39-s1/config.toml
ABL_RUNS=runs/ablation41
. docs/results/eval/ablation-final/lib.sh   # train, h10
train c-h0-s1 1 0 & train c-h1-s1 1 1 & wait
train c-h0-s2 2 0 & train c-h10-s1 1 10 "${h10[@]}" & wait
train c-h1-s2 2 1 & train c-h10-s2 2 10 "${h10[@]}" & wait
# A third training seed of H = 1 (STUDY row 42), trained beside c-h10-s2's resumption:
train c-h1-s3 3 1
