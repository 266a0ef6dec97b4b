#!/usr/bin/env bash
# A learner, a zenohd router and two actors as separate "hosts": four Linux network namespaces
# joined by a bridge that lives in a fifth namespace, so all traffic stays inside them (the
# root namespace has no route to 10.77.0.0/24). Checks that training progresses across them:
# both actors join, the learner's policy versions advance, and the actors act with them; then
# that one actor's link going down for 10 s (a partition, not a signal) does not stall the
# learner or cost it the healthy actor.
# Needs root (CAP_NET_ADMIN) and iproute2. Usage: deploy/netns-test.sh [SECONDS]
set -euo pipefail
cd "$(dirname "$0")/.."
SECS=${1:-20}
BIN=${BIN:-target/release}
ZENOHD=${ZENOHD:-target/tools/bin/zenohd}
TAG=rv$$
WORK=target/netns-test
rm -rf "$WORK" && mkdir -p "$WORK"
HOSTS=(router learner actor0 actor1)

cleanup() {
  {
    for h in "${HOSTS[@]}"; do ip netns pids "$TAG-$h" | xargs -r kill -9 || true; done
    wait || true
    for h in "${HOSTS[@]}" sw; do ip netns del "$TAG-$h" || true; done
  } 2>/dev/null
}
trap cleanup EXIT

ip netns add "$TAG-sw"
ip -n "$TAG-sw" link add br0 type bridge
ip -n "$TAG-sw" link set br0 up
i=1
for h in "${HOSTS[@]}"; do
  ip netns add "$TAG-$h"
  ip link add "v$TAG$i" type veth peer name eth0 netns "$TAG-$h"
  ip link set "v$TAG$i" netns "$TAG-sw"
  ip -n "$TAG-sw" link set "v$TAG$i" master br0 up
  ip -n "$TAG-$h" addr add "10.77.0.$i/24" dev eth0
  ip -n "$TAG-$h" link set eth0 up
  ip -n "$TAG-$h" link set lo up
  i=$((i + 1))
done
ROUTER=tcp/10.77.0.1:7447
# Isolation: the root namespace holds no address or link of the test network.
if ip -o addr | grep -q '10\.77\.0\.' || ip -o link | grep -q "v$TAG"; then
  echo "FAIL: the test network leaks into the root namespace"; exit 1
fi

cat > "$WORK/run.toml" <<TOML
run_name = "netns"
seed = 5
total_env_steps = 100_000_000
[rollout]
num_envs = 8
actors = 2
steps_per_env = 32
synchronous = false
max_policy_lag = 2
[ppo]
epochs = 2
minibatch_size = 256
threads = 1
[policy]
history_encoder = [16]
preview_encoder = [8]
actor_hidden = [32, 32]
critic_hidden = [32, 32]
[eval]
every_updates = 0
[checkpoint]
every_updates = 20
[env]
profile = "paper"
episode_steps = 150
[env.task]
kind = "hover"
TOML

ip netns exec "$TAG-router" "$ZENOHD" -l "$ROUTER" --no-multicast-scouting > "$WORK/router.log" 2>&1 &
NET=(--mode client --connect "$ROUTER")
ip netns exec "$TAG-learner" "$BIN/roverfly-learner" --config "$WORK/run.toml" --runs-dir "$WORK/runs" \
  --quiet "${NET[@]}" > "$WORK/learner.log" 2>&1 &
for a in 0 1; do
  ip netns exec "$TAG-actor$a" "$BIN/roverfly-actor" run --run netns --id $a --report-every 1 "${NET[@]}" \
    > "$WORK/actor$a.log" 2>&1 &
done
sleep "$SECS"

updates=$(grep -c ',charts/SPS,' "$WORK/runs/netns/metrics.csv" 2>/dev/null || echo 0)
fail=0
for a in 0 1; do
  grep -q "actor $a joined" "$WORK/learner.log" || { echo "FAIL: the learner never saw actor $a"; fail=1; }
  v=$(grep -o 'policy v[0-9]*' "$WORK/actor$a.log" | tail -1 | tr -dc 0-9)
  echo "actor $a: acting with policy v${v:-none}"
  [ "${v:-0}" -ge 5 ] || { echo "FAIL: actor $a did not receive new weights"; fail=1; }
done
echo "learner: $updates updates in ${SECS}s across namespaces"
[ "$updates" -ge 10 ] || { echo "FAIL: training did not progress"; fail=1; }

# Partition: actor 1's link goes down for PART seconds (no signal: its process runs on and
# its TCP connection to the router just stops carrying anything). The learner must go on
# with actor 0 alone: at most 2 s between updates, and actor 0 never declared lost.
PART=${PART:-10}
if [ $fail -eq 0 ]; then
  t0=$(date +%s.%N)
  ip -n "$TAG-actor1" link set eth0 down
  sleep "$PART"
  t1=$(date +%s.%N)
  ip -n "$TAG-actor1" link set eth0 up
  sleep 3
  gap=$(awk -F, -v t0="$t0" -v t1="$t1" '
    $3 == "charts/SPS" { t = $2 + 0; if (t >= t0 - 2 && t <= t1 + 2) { if (p > 0 && t - p > g) g = t - p; p = t; n++ } }
    END { printf "%.2f %d", g, n }' "$WORK/runs/netns/metrics.csv")
  echo "partition: actor 1 cut off for ${PART}s; longest gap between updates ${gap% *} s over ${gap#* } updates"
  awk -v g="${gap% *}" 'BEGIN { exit !(g <= 2.0) }' || { echo "FAIL: one lost host stalled the learner"; fail=1; }
  [ "${gap#* }" -ge 10 ] || { echo "FAIL: too few updates during the partition"; fail=1; }
  if grep -q "actor 0 (incarnation [0-9]*) lost" "$WORK/learner.log"; then
    echo "FAIL: the healthy actor was declared lost"; fail=1
  fi
  # What the cut cost, as the learner counts it: chunks actor 1 sent into the dead link.
  missing=$(awk -F, '$3 == "wire/missing_chunks" { m = $4 } END { print m + 0 }' "$WORK/runs/netns/metrics.csv")
  echo "partition: wire/missing_chunks $missing"
fi
# Secured: the same hosts on mutual TLS with the router's access control and signed weights
# (the recipe of deploy/README.md). The cluster trains; a host without a certificate finds no
# learner; a host with actor 1's certificate posing as actor 0 is not let in as actor 0.
if [ $fail -eq 0 ] && command -v openssl >/dev/null 2>&1; then
  for h in router learner actor0 actor1; do ip netns pids "$TAG-$h" | xargs -r kill -9 || true; done
  sleep 1
  PKI=$WORK/pki
  bash deploy/make-certs.sh "$PKI" 10.77.0.1 learner actor-0 actor-1 eval-lab > /dev/null
  SROUTER=tls/10.77.0.1:7448
  printf 'prefix = "roverfly"\nrun = "netns-tls"\nlisten = "%s"\nca = "%s"\ncertificate = "%s"\nprivate_key = "%s"\nactors = [0, 1]\nevaluators = ["lab"]\nlease_ms = 3000\n' \
    "$SROUTER" "$PKI/ca.pem" "$PKI/router.pem" "$PKI/router.key" > "$WORK/cluster.toml"
  python3 deploy/router-config.py "$WORK/cluster.toml" > "$WORK/zenohd-secure.json5"
  "$BIN/roverfly-learner" --keygen "$WORK/keys" > "$WORK/keygen.log"
  PUB=$(cat "$WORK/keys/learner.pub")
  tls() { echo --set "net.tls.ca=\"$PKI/ca.pem\"" --set "net.tls.certificate=\"$PKI/$1.pem\"" \
    --set "net.tls.private_key=\"$PKI/$1.key\"" --set net.lease_ms=3000; }
  ip netns exec "$TAG-router" "$ZENOHD" -c "$WORK/zenohd-secure.json5" > "$WORK/router-tls.log" 2>&1 &
  sleep 1
  # shellcheck disable=SC2046
  ip netns exec "$TAG-learner" "$BIN/roverfly-learner" --config "$WORK/run.toml" --runs-dir "$WORK/runs" \
    --set run_name='"netns-tls"' --quiet --mode client --connect "$SROUTER" \
    --set "net.signing_key=\"$WORK/keys/learner.key\"" $(tls learner) > "$WORK/learner-tls.log" 2>&1 &
  LPID=$!
  # shellcheck disable=SC2046
  ip netns exec "$TAG-actor0" "$BIN/roverfly-actor" run --run netns-tls --id 0 --report-every 1 \
    --mode client --connect "$SROUTER" --set "net.learner_key=\"$PUB\"" $(tls actor-0) \
    > "$WORK/actor0-tls.log" 2>&1 &
  # shellcheck disable=SC2046
  ip netns exec "$TAG-actor1" "$BIN/roverfly-actor" run --run netns-tls --id 0 --report-every 1 \
    --mode client --connect "$SROUTER" --set "net.learner_key=\"$PUB\"" $(tls actor-1) \
    > "$WORK/impostor-tls.log" 2>&1 &
  if [ "${NOCERT:-1}" = 1 ]; then
    ip netns exec "$TAG-actor1" "$BIN/roverfly-actor" run --run netns-tls --id 1 --wait 6 \
      --mode client --connect "tcp/10.77.0.1:7448" > "$WORK/nocert.log" 2>&1 &
  fi
  # An evaluator with its own certificate follows the run from actor 1's host.
  # shellcheck disable=SC2046
  ip netns exec "$TAG-actor1" "$BIN/roverfly-eval" follow --run netns-tls --max-evals 1 --wait 20 \
    --episodes 1 --tracking-seconds 1 --quiet --out "$WORK/eval-follow" --mode client \
    --connect "$SROUTER" --set "net.learner_key=\"$PUB\"" $(tls eval-lab) > "$WORK/eval-tls.log" 2>&1 &
  sleep "$SECS"
  tls_updates=$(grep -c ',charts/SPS,' "$WORK/runs/netns-tls/metrics.csv" 2>/dev/null || echo 0)
  v=$(grep -o 'policy v[0-9]*' "$WORK/actor0-tls.log" | tail -1 | tr -dc 0-9)
  echo "secured: $tls_updates updates in ${SECS}s; actor 0 acting with policy v${v:-none}"
  # The secured learner must still be running: zenoh-link-tls 1.10.2 raced its reader against
  # its writer inside rustls and crashed it (SIGSEGV, SIGILL) in about half of these phases,
  # with the links dropping 2 to 21 times in 15 s; the vendored fix
  # (common/zenoh/vendor/VENDORED.md) ends both.
  if ! kill -0 "$LPID" 2>/dev/null; then
    lst=0; wait "$LPID" || lst=$?
    echo "FAIL: the secured learner exited (status $lst) after $tls_updates update(s)"; fail=1
  fi
  [ "$tls_updates" -ge 10 ] || { echo "FAIL: the secured cluster did not train"; fail=1; }
  [ "${v:-0}" -ge 5 ] || { echo "FAIL: the secured actor did not receive new weights"; fail=1; }
  if grep -q "policy v" "$WORK/nocert.log"; then
    echo "FAIL: a host without a certificate joined the run"; fail=1
  fi
  if grep -q "a restarted process" "$WORK/learner-tls.log"; then
    echo "FAIL: a host with actor 1's certificate was let in as actor 0"; fail=1
  fi
  if [ -s "$WORK/eval-follow/curve.csv" ]; then
    echo "secured: the evaluator (certificate eval-lab) evaluated $(($(wc -l < "$WORK/eval-follow/curve.csv") - 1)) version(s)"
  else
    echo "FAIL: the evaluator with its certificate could not follow the run"; fail=1
  fi
  drops=$(grep -c 'lost;' "$WORK/learner-tls.log" || true)
  echo "secured: actor 0's link dropped $drops time(s)"
  # Nothing cuts these links: a drop is a broken link. One is tolerated (a slow CI machine can
  # miss a 3 s lease once).
  [ "$drops" -le 1 ] || { echo "FAIL: the secured links dropped $drops times"; fail=1; }
  grep -q "plain TCP" "$WORK/learner-tls.log" && { echo "FAIL: the secured learner ran on plain TCP"; fail=1; }
fi
if [ $fail -ne 0 ]; then
  for f in "$WORK"/*.log; do echo "== $f"; tail -n 20 "$f"; done
  exit 1
fi
echo "netns test passed"
