#!/usr/bin/env bash
# deploy/launch.sh for real on this machine: `ssh HOST CMD` and `scp FILES HOST:` are replaced
# by shims that run CMD and copy FILES here (in a scratch home), and everything else is the
# script as a user runs it: it starts the router, the learner and two actors, they train,
# and `launch.sh stop` stops exactly the processes it started (the learner with its final
# checkpoint), while an unrelated roverfly-actor on the same host keeps running.
# Uses port 7447 (deploy/zenohd.json5). Usage: deploy/launch-test.sh   (BIN: the binaries)
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
BIN=${BIN:-target/release}
ZENOHD=${ZENOHD:-target/tools/bin/zenohd}
WORK=$REPO/target/launch-test
rm -rf "$WORK" && mkdir -p "$WORK/home" "$WORK/shims" "$WORK/bin"
for b in roverfly-learner roverfly-actor; do ln -s "$REPO/$BIN/$b" "$WORK/bin/$b"; done
ln -s "$(cd "$(dirname "$ZENOHD")" && pwd)/$(basename "$ZENOHD")" "$WORK/bin/zenohd"
# ssh HOST CMD: CMD in the scratch home. scp [-q] FILES HOST:: FILES into it.
cat > "$WORK/shims/ssh" <<SHIM
#!/usr/bin/env bash
shift; cd "$WORK/home" && exec bash -c "\$*"
SHIM
cat > "$WORK/shims/scp" <<SHIM
#!/usr/bin/env bash
args=(); for a in "\$@"; do [ "\$a" = -q ] || args+=("\$a"); done
cp "\${args[@]:0:\${#args[@]}-1}" "$WORK/home/"
SHIM
chmod +x "$WORK/shims/ssh" "$WORK/shims/scp"
export PATH="$WORK/shims:$PATH" BIN_DIR="$WORK/bin"

fail=0
# A roverfly-actor this script did not start (waiting for a run that never comes).
"$BIN/roverfly-actor" run --run decoy --id 9 --wait 600 --listen tcp/127.0.0.1:0 \
  > "$WORK/decoy.log" 2>&1 &
DECOY=$!
trap 'kill -9 $DECOY 2>/dev/null || true; for f in "$WORK"/home/roverfly-logs/*.pid; do [ -e "$f" ] && kill -9 "$(cat "$f")" 2>/dev/null; done; true' EXIT

bash deploy/launch.sh localhost "localhost" 2 > "$WORK/launch.log"
LOGS=$WORK/home/roverfly-logs
for f in zenohd learner actor0 actor1; do
  [ -s "$LOGS/$f.pid" ] || { echo "FAIL: launch.sh recorded no PID for $f"; fail=1; }
done
# Training: both actors act with policies the learner published.
for _ in $(seq 120); do
  a0=$(grep -o 'policy v[0-9]*' "$LOGS/actor0.log" 2>/dev/null | tail -1 | tr -dc 0-9 || true)
  a1=$(grep -o 'policy v[0-9]*' "$LOGS/actor1.log" 2>/dev/null | tail -1 | tr -dc 0-9 || true)
  [ "${a0:-0}" -ge 3 ] && [ "${a1:-0}" -ge 3 ] && break
  sleep 1
done
echo "launch: actors acting with policies v${a0:-none} and v${a1:-none}"
[ "${a0:-0}" -ge 3 ] && [ "${a1:-0}" -ge 3 ] || { echo "FAIL: the launched cluster did not train"; fail=1; }

PIDS=$(cat "$LOGS"/*.pid)
bash deploy/launch.sh stop localhost "localhost" >> "$WORK/launch.log"
for p in $PIDS; do
  if kill -0 "$p" 2>/dev/null; then echo "FAIL: process $p that launch.sh started still runs"; fail=1; fi
done
ls "$LOGS"/*.pid >/dev/null 2>&1 && { echo "FAIL: PID files left behind"; fail=1; }
kill -0 "$DECOY" 2>/dev/null || { echo "FAIL: stop ended a process it did not start"; fail=1; }
grep -q "stopped at update" "$LOGS/learner.log" \
  || { echo "FAIL: the learner did not stop with a final checkpoint"; fail=1; }
[ -e "$WORK/home/roverfly-runs/cluster/checkpoints/latest" ] \
  || { echo "FAIL: no checkpoint in the learner's run folder"; fail=1; }
if [ $fail -ne 0 ]; then
  for f in "$WORK/launch.log" "$LOGS"/*.log "$WORK/decoy.log"; do echo "== $f"; tail -n 15 "$f"; done
  exit 1
fi
echo "launch test passed: started, trained, and stopped only its own processes"
