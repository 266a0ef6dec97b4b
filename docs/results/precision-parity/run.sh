#!/usr/bin/env bash
# Learning parity of the bf16 and f32 learners: configs/hover.toml, 3 training seeds in each
# precision, 4 M env steps each (the linear learning-rate decay spans the 4 M). Runs are
# sequential (one at a time on the 2-core machine); the learning itself does not depend on the
# machine's load (synchronous local mode is deterministic for a seed).
#   bash docs/results/precision-parity/run.sh [RUNS_DIR]
# then: python3 docs/results/precision-parity/summarise.py RUNS_DIR
# The runs observed the centre of mass (before observation.quad_point existed), hence the --set.
set -euo pipefail
cd "$(dirname "$0")/../../.."
runs=${1:-runs/precision-parity}
mkdir -p "$runs"
for seed in 1 2 3; do
  for prec in f32 bf16; do
    name=hover-$prec-s$seed
    [ -e "$runs/$name/checkpoints" ] && continue
    target/release/roverfly-learner --local --config configs/hover.toml --runs-dir "$runs" \
      --set run_name="$name" --set seed="$seed" --set total_env_steps=4000000 \
      --set ppo.precision="$prec" --set env.observation.quad_point=centre_of_mass --quiet
  done
done
