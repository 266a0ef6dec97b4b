#!/usr/bin/env bash
# End-to-end env steps/s of the plain PPO recipe (configs/ppo.toml: the paper's task; the
# default adds a behaviour-cloning term on top of the same rollout and update) on this host:
# --local, then one peer-mode learner with 1, 2 and 4 actor processes. The batch is 2048 env steps (rollout.actors = 1 × 32 envs × 64 steps) in
# every case; evaluation is off. Usage: deploy/bench-throughput.sh [SECONDS] [extra --set ...]
set -euo pipefail
cd "$(dirname "$0")/.."
SECS=${1:-60}
shift || true
BIN=target/release
WORK=target/bench-throughput
rm -rf "$WORK" && mkdir -p "$WORK"
SETS=(--config configs/ppo.toml --set rollout.actors=1 --set eval.every_updates=0 --set checkpoint.every_updates=100000 "$@")

sps() { # last charts/SPS of a run folder
  awk -F, '$3 == "charts/SPS" { v = $4 } END { printf "%.0f", v }' "$1/metrics.csv"
}

timeout "$SECS" "$BIN/roverfly-learner" --local --runs-dir "$WORK" --set run_name=local --quiet \
  "${SETS[@]}" > "$WORK/local.log" 2>&1 || true
echo "local (1 actor thread): $(sps "$WORK/local") env steps/s"

for n in 1 2 4; do
  port=$((17450 + n))
  "$BIN/roverfly-learner" --runs-dir "$WORK" --set run_name=dist$n --quiet --listen "tcp/127.0.0.1:$port" \
    "${SETS[@]}" > "$WORK/learner$n.log" 2>&1 &
  lp=$!
  pids=()
  for ((k = 0; k < n; k++)); do
    "$BIN/roverfly-actor" run --run dist$n --id $k --connect "tcp/127.0.0.1:$port" --report-every 0 \
      > "$WORK/actor$n-$k.log" 2>&1 &
    pids+=($!)
  done
  sleep "$SECS"
  kill -INT "$lp" "${pids[@]}" 2>/dev/null || true
  wait "$lp" 2>/dev/null || true
  wait "${pids[@]}" 2>/dev/null || true
  echo "distributed, $n actor process(es): $(sps "$WORK/dist$n") env steps/s"
done
