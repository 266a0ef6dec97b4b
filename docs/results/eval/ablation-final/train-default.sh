#!/usr/bin/env bash
# The history ablation at row 33c of the accuracy study, the default recipe until 2026-12-24
# (the plain recipe plus behaviour cloning toward 178 176 committed rows recorded at H = 5, and
# a fifth of the episodes without payload; the configuration its seed-1 run wrote, whose
# settings `row33c` below repeats), 8 M env steps per run, two runs at a time with
# ppo.threads=1 on the 2-core VM. H = 5 is the default itself: the study's row 33c runs at
# training seeds 1 and 2 (docs/results/study/screening/s-dagger1np-s1, -s2), whose last
# checkpoints are kept as run folders in default/runs/d-h5-s1 and -s2.
#
# H = 0 and 1 take the committed rows cut to their history (the learner does it). H = 10 needs
# rows observed ten steps back: the two committed searches are replayed (no search, the same
# corrections flown again) and recorded with history 10, 15 and 5 min on one core. Cut back to
# H = 5 those rows are the committed files to the bit.
# The recipe is read from docs/results/eval/ablation-final/default/runs/d-h5-s1/config.toml
# (the configuration that run wrote), not from
# configs/default.toml, which has moved on since; only the run name, seed, update threads,
# history and the options below are set on top.
set -euo pipefail
cd "$(dirname "$0")/../../../.."
bin=${BIN:-target/release}
demos=docs/results/study/demos
mkdir -p runs/rec runs/ablation
"$bin/roverfly-eval" recover docs/results/study/final-s1/run --suites tracking,grid --seed 7200001 \
  --episodes 3200 --grid-episodes 128 --tracking-seconds 4 --threads 1 --quiet \
  --out runs/rec/replay-7200001-h10 --replay $demos/recover-seed7200001/recoveries.json.gz \
  --demonstrations runs/rec/r7200001-h10.safetensors.gz --record-history 10 &
"$bin/roverfly-eval" recover docs/results/study/screening/s-bcbig05-s1 --suites tracking,grid \
  --seed 7400001 --episodes 1600 --grid-episodes 64 --tracking-seconds 4 --threads 1 --quiet \
  --out runs/rec/replay-7400001-h10 --replay $demos/recover-seed7400001/recoveries.json.gz \
  --demonstrations runs/rec/r7400001-h10.safetensors.gz --record-history 10 &
wait
row33c=(--set 'policy.history_encoder=[128,64]' --set 'policy.preview_encoder=[64,32]'
  --set 'policy.actor_hidden=[256,256]' --set 'policy.critic_hidden=[256,256]'
  --set "ppo.demonstrations.more_files=[\"$demos/bcbig05-s1-seed7400001.safetensors.gz\"]"
  --set 'env.sim.rate_controller.ki=[0.2,0.2,0.05]'
  --set 'env.sim.rate_controller.integral_limit=[0.15,0.15,0.05]')
train() { # name seed history [--set ...]
  local name=$1 seed=$2 h=$3
  shift 3
  "$bin/roverfly-learner" --local --config docs/results/eval/ablation-final/default/runs/d-h5-s1/config.toml --runs-dir runs/ablation \
    --set run_name="$name" --set seed="$seed" --set ppo.threads=1 "${row33c[@]}" \
    --set env.observation.history="$h" "$@" --quiet > "runs/ablation/$name.log" 2>&1
}
h10=(--set ppo.demonstrations.file=runs/rec/r7200001-h10.safetensors.gz
  --set 'ppo.demonstrations.more_files=["runs/rec/r7400001-h10.safetensors.gz"]')
train d-h0-s1 1 0 & train d-h1-s1 1 1 & wait
train d-h0-s2 2 0 & train d-h10-s1 1 10 "${h10[@]}" & wait
train d-h10-s2 2 10 "${h10[@]}" & train d-h1-s2 2 1 & wait
out=docs/results/eval/ablation-final/default
for seed in 1 2; do
  "$bin/roverfly-eval" ablation runs/ablation/d-h0-s$seed runs/ablation/d-h1-s$seed \
    $out/runs/d-h5-s$seed runs/ablation/d-h10-s$seed --episodes 32 --threads 1 --quiet \
    --out $out/seed$seed
done
for run in runs/ablation/d-h{0,1,10}-s{1,2}; do
  "$bin/roverfly-eval" run "$run" --suites tracking --episodes 1000 --tracking-seconds 4 \
    --seed 7300001 --threads 1 --quiet --out "$out/heldout/$(basename "$run")"
done
