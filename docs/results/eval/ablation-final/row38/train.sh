#!/usr/bin/env bash
# The history ablation at row 38 of the accuracy study (configs/default.toml since
# 2026-12-24): 8 M env steps per run, two runs at a time with ppo.threads=1 on the 2-core VM.
# H = 5 is the default itself: the study's row 38 runs at training seeds 1 and 2
# (docs/results/study/screening/s-flattrack-s1, -s2).
#
# H = 0 and 1 take the committed rows cut to their history (the learner does it). H = 10 needs
# rows observed ten steps back. Two of the three files were replayed at history 10 for the
# ablation at row 33c (../default/demos/); the third search, row 38's searched starts, is
# replayed here (no search: the same corrections flown again, recorded with history 10).
# The recipe is read from docs/results/study/screening/s-flattrack-s1/config.toml
# (the configuration that run wrote), not from
# configs/default.toml, which has moved on since; only the run name, seed, update threads,
# history and the options below are set on top.
set -euo pipefail
cd "$(dirname "$0")/../../../../.."
bin=${BIN:-target/release}
demos=docs/results/study/demos
mkdir -p runs/rec38 runs/ablation38
replays() {
  "$bin/roverfly-eval" recover docs/results/study/timing/idle-1 --objective track --suites tracking,hover \
    --only tracking/payload,hover/payload --episodes 96 --tracking-seconds 6 --seed 7600001 \
    --iterations 25 --population 32 --window-seconds 3 --settle-seconds 2 --threads 1 --quiet \
    --out runs/rec38/replay-7600001-h10 \
    --replay docs/results/study/transient/seed7600001/recoveries.json.gz \
    --demonstrations runs/rec38/r7600001-h10.safetensors.gz --record-history 10
}
# Row 38 has the paper profile's rate loop (row 39 changed it); s-flattrack-s1's configuration
# holds it already, the two settings below say so.
row38=(--set 'env.sim.rate_controller.ki=[0.2,0.2,0.05]'
  --set 'env.sim.rate_controller.integral_limit=[0.15,0.15,0.05]')
train() { # name seed history [--set ...]
  local name=$1 seed=$2 h=$3
  shift 3
  "$bin/roverfly-learner" --local --config docs/results/study/screening/s-flattrack-s1/config.toml --runs-dir runs/ablation38 --set run_name="$name" \
    --set seed="$seed" --set ppo.threads=1 --set env.observation.history="$h" "${row38[@]}" "$@" --quiet \
    > "runs/ablation38/$name.log" 2>&1
}
h10d=docs/results/eval/ablation-final/default/demos
h10=(--set ppo.demonstrations.file=$h10d/recipe-s1-seed7200001-h10.safetensors.gz
  --set "ppo.demonstrations.more_files=[\"$h10d/bcbig05-s1-seed7400001-h10.safetensors.gz\",\"docs/results/eval/ablation-final/row38/demos/track-s1-seed7600001-h10.safetensors.gz\"]")
train a-h0-s1 1 0 & train a-h1-s1 1 1 & wait
replays & train a-h0-s2 2 0 & wait
train a-h10-s1 1 10 "${h10[@]}" & train a-h1-s2 2 1 & wait
train a-h10-s2 2 10 "${h10[@]}"
