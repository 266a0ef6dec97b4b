#!/usr/bin/env bash
# One screening run of the accuracy study: the recipe in CONFIG (default: the tracking recipe,
# docs/results/tracking-config.toml) with the given overrides, trained for STEPS env steps
# (seed 1 unless --set seed=N), then its best checkpoint through the evaluator's default
# protocol. The study ran two of these at a time on the 2-core VM, each with
# `--set ppo.threads=1`.
#
#   docs/results/study/run.sh NAME STEPS [--set key=value ...]
#   e.g. docs/results/study/run.sh s-bo 8000000 --set ppo.threads=1 \
#          --set env.observation.quad_point=body_origin
#
# Writes runs/study/NAME (the run), runs/study/NAME/eval (the evaluation) and appends a line
# with the training and evaluation seconds to runs/study/done.txt.
set -euo pipefail
cd "$(dirname "$0")/../../.."
name=$1
steps=$2
shift 2
config=${CONFIG:-docs/results/tracking-config.toml}
bin=${BIN:-target/release}
mkdir -p runs/study
start=$(date +%s)
"$bin/roverfly-learner" --local --config "$config" --runs-dir runs/study \
  --set run_name="$name" --set total_env_steps="$steps" "$@" --quiet > "runs/study/$name.log" 2>&1
mid=$(date +%s)
"$bin/roverfly-eval" run "runs/study/$name" --best --episodes 16 --threads 1 --quiet \
  --out "runs/study/$name/eval" >> "runs/study/$name.log" 2>&1
end=$(date +%s)
echo "$name train_s=$((mid - start)) eval_s=$((end - mid)) args=$*" >> runs/study/done.txt
