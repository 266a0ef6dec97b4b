#!/usr/bin/env bash
# Builds and installs the Zenoh router the cluster runs: zenohd 1.10.x (its own Cargo.lock,
# --locked) with two changes.
#  - Only the TCP and TLS transports, which is all the cluster uses. The defaults also bring
#    QUIC, WebSocket, UDP, Unix sockets, compression and user/key authentication, which is
#    most of zenohd's compile time.
#  - The workspace's fixed zenoh-link-tls patched in (common/zenoh/vendor/VENDORED.md), so the
#    router's TLS links do not race their reader against their writer either.
# Usage: deploy/install-zenohd.sh [ROOT]   (default target/tools; the binary is ROOT/bin/zenohd)
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=${1:-target/tools}
exec cargo install -q zenohd --version "~1.10" --locked --root "$ROOT" --no-default-features \
  --features zenoh/transport_tcp,zenoh/transport_tls \
  --config "patch.crates-io.zenoh-link-tls.path=\"$PWD/common/zenoh/vendor/zenoh-link-tls\""
