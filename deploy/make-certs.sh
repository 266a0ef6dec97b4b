#!/usr/bin/env bash
# Makes the certificates of a secured (mutual-TLS) RoVerFly cluster with openssl: a private
# certificate authority, and one key and certificate per process, whose common name is its
# role, which the router's access control reads (deploy/router-config.py):
#   router            the zenohd router (its certificate also names the router's address)
#   learner           the learner
#   actor-<id>        actor <id> (`roverfly-actor run --id <id>`)
#   eval-<name>       an evaluator (`roverfly-eval follow`)
#
#   deploy/make-certs.sh OUT_DIR ROUTER_ADDRESS NAME [NAME ...]
#   e.g. deploy/make-certs.sh ~/roverfly-pki 10.0.0.1 learner actor-0 actor-1 eval-lab
#
# Writes OUT_DIR/ca.pem (give it to every host), OUT_DIR/ca.key (keep it offline: it signs
# new members), and OUT_DIR/<name>.pem + OUT_DIR/<name>.key per name (copy each pair to its
# host only). Keys are made readable by their owner only (mode 600); the processes refuse
# keys that others can read. Never put OUT_DIR in the repository. Running it again with new
# names adds members under the same CA; existing files are never overwritten.
set -euo pipefail
if [ $# -lt 3 ]; then
  sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'
  exit 2
fi
out=$1
router_addr=$2
shift 2
umask 077
mkdir -p "$out"
DAYS=${DAYS:-825}

if [ ! -f "$out/ca.pem" ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days "$DAYS" \
    -subj "/CN=roverfly-ca" -keyout "$out/ca.key" -out "$out/ca.pem" 2>/dev/null
  echo "made the certificate authority $out/ca.pem"
fi

issue() { # name, subjectAltName
  local name=$1 san=$2
  if [ -f "$out/$name.pem" ]; then
    echo "kept $out/$name.pem (exists)"
    return
  fi
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$name" \
    -keyout "$out/$name.key" -out "$out/$name.csr" 2>/dev/null
  printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\n' "$san" > "$out/$name.ext"
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
    -CAcreateserial -days "$DAYS" -extfile "$out/$name.ext" -out "$out/$name.pem" 2>/dev/null
  rm -f "$out/$name.csr" "$out/$name.ext"
  chmod 600 "$out/$name.key"
  echo "made $out/$name.pem and $out/$name.key (CN=$name)"
}

case $router_addr in
  *[!0-9.]*) router_san="DNS:$router_addr" ;;
  *) router_san="IP:$router_addr" ;;
esac
issue router "$router_san,DNS:router"
for name in "$@"; do
  case $name in
    learner | actor-[0-9]* | eval-[A-Za-z0-9_]*) ;;
    *)
      echo "skipped \`$name\`: names are learner, actor-<id> or eval-<name>" >&2
      continue
      ;;
  esac
  issue "$name" "DNS:$name"
done
chmod 600 "$out"/*.key
