#!/usr/bin/env bash
# Starts a router and a learner on LEARNER_HOST and N actors spread over ACTOR_HOSTS, over ssh,
# with the binaries already installed in BIN_DIR on every host (see deploy/README.md).
#   deploy/launch.sh LEARNER_HOST "hostA hostB" 4
# Logs go to ~/roverfly-logs on each host, with the PID of every process started there
# (`*.pid`); `deploy/launch.sh stop ...` stops exactly those processes, by PID.
set -euo pipefail
ACTION=start
if [ "${1:-}" = stop ]; then ACTION=stop; shift; fi
LEARNER_HOST=${1:?learner host}
read -r -a ACTOR_HOSTS <<< "${2:?actor hosts}"
N=${3:-${#ACTOR_HOSTS[@]}}
BIN_DIR=${BIN_DIR:-/usr/local/bin}
PORT=${PORT:-7447}
RUN_DIR=${RUN_DIR:-roverfly-runs}
ROUTER="tcp/$LEARNER_HOST:$PORT"

# Stops the processes whose PID files match $1 (a glob under ~/roverfly-logs): signal $2, up to
# 30 s to exit, then SIGTERM; removes the PID files. Runs on the remote host.
STOP_PIDS='stop_pids() { for f in roverfly-logs/$1; do [ -e "$f" ] || continue; p=$(cat "$f"); \
  if kill -0 "$p" 2>/dev/null; then kill -"$2" "$p"; for _ in $(seq 30); do kill -0 "$p" 2>/dev/null || break; sleep 1; done; \
  kill -0 "$p" 2>/dev/null && kill -TERM "$p"; fi; rm -f "$f"; done; }'

if [ "$ACTION" = stop ]; then
  for h in "${ACTOR_HOSTS[@]}"; do ssh "$h" "$STOP_PIDS; stop_pids 'actor*.pid' INT"; done
  # The learner first (it writes its last checkpoint on SIGINT), then its router.
  ssh "$LEARNER_HOST" "$STOP_PIDS; stop_pids learner.pid INT; stop_pids zenohd.pid TERM"
  exit 0
fi

scp deploy/zenohd.json5 deploy/learner.toml "$LEARNER_HOST:"
# `mkdir … && { nohup CMD & echo $! > PIDFILE; }`: the braces make $! CMD's own PID (without
# them `mkdir && nohup CMD &` backgrounds a subshell, whose PID was recorded instead of CMD's,
# and the PID file was written before mkdir had made its folder).
ssh "$LEARNER_HOST" "mkdir -p roverfly-logs && { nohup $BIN_DIR/zenohd -c zenohd.json5 > roverfly-logs/zenohd.log 2>&1 < /dev/null & echo \$! > roverfly-logs/zenohd.pid; }"
ssh "$LEARNER_HOST" "if [ -e $RUN_DIR/cluster/checkpoints/latest ]; then R='--resume $RUN_DIR/cluster'; else R='--config learner.toml --runs-dir $RUN_DIR'; fi; \
  nohup $BIN_DIR/roverfly-learner \$R --connect $ROUTER --quiet > roverfly-logs/learner.log 2>&1 < /dev/null & \
  echo \$! > roverfly-logs/learner.pid"
for ((k = 0; k < N; k++)); do
  h=${ACTOR_HOSTS[$((k % ${#ACTOR_HOSTS[@]}))]}
  scp -q deploy/actor.toml "$h:"
  ssh "$h" "mkdir -p roverfly-logs && { nohup $BIN_DIR/roverfly-actor run --run cluster --id $k \
    --config actor.toml --connect $ROUTER > roverfly-logs/actor$k.log 2>&1 < /dev/null & echo \$! > roverfly-logs/actor$k.pid; }"
  echo "actor $k on $h"
done
echo "learner and router on $LEARNER_HOST ($ROUTER); follow it with: ssh $LEARNER_HOST tail -f roverfly-logs/learner.log"
