#!/usr/bin/env bash
# The history ablation at row 39 of the accuracy study (configs/default.toml since
# 2026-12-24): 8 M env steps per run, two runs at a time with ppo.threads=1 on the 2-core VM.
# H = 5 is the default itself: the study's row 39 runs at training seeds 1 and 2
# (docs/results/study/screening/s-rateI38-s1, -s2).
#
# H = 0 and 1 take the committed rows cut to their history (the learner does it). H = 10 reads
# the three files replayed at history 10 (../default/demos/ and ../row38/demos/), which cut
# back to H = 5 are the default's rows to the bit (../row38/check_cut.py).
# `--config configs/default.toml` reads the file, not the copy compiled into the binary: a
# binary built before row 39 was adopted still embeds row 38 (the first two runs of
# 2026-12-24 trained row 38 that way; they are kept as row 38 replicates in ../row38/).
set -euo pipefail
cd "$(dirname "$0")/../../../../.."
bin=${BIN:-target/release}
mkdir -p runs/ablation39
train() { # name seed history [--set ...]
  local name=$1 seed=$2 h=$3
  shift 3
  "$bin/roverfly-learner" --local --config configs/default.toml --runs-dir runs/ablation39 \
    --set run_name="$name" \
    --set seed="$seed" --set ppo.threads=1 --set env.observation.history="$h" "$@" --quiet \
    > "runs/ablation39/$name.log" 2>&1
}
a=docs/results/eval/ablation-final
h10=(--set ppo.demonstrations.file=$a/default/demos/recipe-s1-seed7200001-h10.safetensors.gz
  --set "ppo.demonstrations.more_files=[\"$a/default/demos/bcbig05-s1-seed7400001-h10.safetensors.gz\",\"$a/row38/demos/track-s1-seed7600001-h10.safetensors.gz\"]")
train b-h0-s1 1 0 & train b-h1-s1 1 1 & wait
train b-h10-s1 1 10 "${h10[@]}" & train b-h0-s2 2 0 & wait
train b-h1-s2 2 1 & train b-h10-s2 2 10 "${h10[@]}" & wait
